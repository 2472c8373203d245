//! Entry points for the `cargo fuzz` targets (`fuzz/`) and the corpus replay test
//! (`tests/fuzz_corpus.rs`): each takes arbitrary bytes and runs them through the parsers and
//! checks a transport runs on a request body, up to the validated request the engine would get.
//! None may panic, abort or allocate by a size the input declares: a refusal is an `Err`, which
//! is fine. The engine itself is not run (it needs the model), so the items are checked with a
//! small model's limits.

use std::collections::HashMap;

use axum::http::HeaderValue;
use prost::Message;

use super::error::ApiError;
use super::oip::{self, InTensor, Param};
use super::proto::inference as pb_oip;
use super::tasks::{self, FramesKey};
use super::{grpc, oip_rest};
use unidwm_runtime::request::{
    parse_ego_json, validate, ModelLimits, PlanRequest, PredictRequest, RawEgo, RawFrame,
    RawRequest, ReconstructRequest, SessionFrameRequest, TaskKind,
};

/// The limits the fuzzed requests are checked against: the embedded model's history length and
/// a 1-megapixel frame limit, so that a frame the fuzzer makes decodes quickly.
pub const LIMITS: ModelLimits = ModelLimits {
    history_frames: 4,
    input_size: (16, 28),
    max_image_pixels: 1 << 20,
    max_answer_pixels: unidwm_runtime::request::DEFAULT_MAX_ANSWER_PIXELS,
};

/// OIP B limit (`--max-batch-items`, at its default).
pub const MAX_BATCH_ITEMS: usize = 16;

/// Body limit for the task bodies (`--body-limit-mb`, at its default).
const BODY_LIMIT: usize = 64 << 20;

/// JSON limit of OIP REST bodies (`--max-json-mb`, at its default).
const JSON_LIMIT: usize = (super::config::DEFAULT_MAX_JSON_MB as usize) << 20;

/// The first byte, and the rest (`(0, [])` for empty input).
fn split_first(data: &[u8]) -> (u8, &[u8]) {
    match data.split_first() {
        Some((b, rest)) => (*b, rest),
        None => (0, &[]),
    }
}

/// Validates raw requests for a task, as every transport does before queueing them.
fn validate_all(task: TaskKind, raws: Vec<RawRequest>) -> Result<(), ApiError> {
    for raw in raws {
        match task {
            TaskKind::Plan => validate::<PlanRequest>(raw, &LIMITS).map(drop),
            TaskKind::Reconstruct => validate::<ReconstructRequest>(raw, &LIMITS).map(drop),
            TaskKind::Predict => validate::<PredictRequest>(raw, &LIMITS).map(drop),
            TaskKind::SessionFrame => validate::<SessionFrameRequest>(raw, &LIMITS).map(drop),
        }
        .map_err(ApiError::from)
        .map_err(oip::tensor_field)?;
    }
    Ok(())
}

/// What `oip::infer` does with parsed OIP inputs before the engine: the task and its options,
/// the sequence parameters, the per-item raw requests, and their validation.
fn oip_items(inputs: Vec<InTensor>, params: &HashMap<String, Param>) -> Result<(), ApiError> {
    let (task, options) = oip::task_options(params)?;
    oip::sequence(params)?;
    let raws = oip::raw_requests(inputs, &options, MAX_BATCH_ITEMS)?;
    validate_all(task, raws)
}

/// `POST /v2/models/{m}/infer`: the first byte says whether an `Inference-Header-Content-Length`
/// header is sent (bit 0) and, with the next two bytes (little-endian), its value, or (bit 1)
/// the next byte as its raw text; the rest is the body.
pub fn oip_rest(data: &[u8]) {
    let _ = oip_rest_request(data);
}

/// [`oip_rest`], answering whether the request passed every check before the engine.
pub fn oip_rest_request(data: &[u8]) -> Result<(), ApiError> {
    let (flags, rest) = split_first(data);
    let (header, body) = match flags & 3 {
        1 if rest.len() >= 2 => (
            Some(u16::from_le_bytes([rest[0], rest[1]]).to_string()),
            &rest[2..],
        ),
        2 | 3 if !rest.is_empty() => (
            Some(String::from_utf8_lossy(&rest[..1]).into_owned()),
            &rest[1..],
        ),
        _ => (None, rest),
    };
    let header = header.and_then(|h| HeaderValue::from_str(&h).ok());
    let (header, inputs) = oip_rest::parse_body(header.as_ref(), body, JSON_LIMIT)?;
    oip_rest::requested_outputs(&header)?;
    let params = oip::params_from_json(header.get("parameters"));
    oip_items(inputs, &params)
}

/// `inference.GRPCInferenceService/ModelInfer`: the bytes as the protobuf message.
pub fn oip_grpc(data: &[u8]) {
    let Ok(r) = pb_oip::ModelInferRequest::decode(data) else {
        return;
    };
    let _ = (|| -> Result<(), ApiError> {
        oip::check_model(&r.model_name, &r.model_version)?;
        let (inputs, params, _) =
            grpc::infer_inputs(r.inputs, r.raw_input_contents, &r.parameters, &r.outputs)?;
        oip_items(inputs, &params)
    })();
}

/// `/v1/plan`, `/v1/reconstruct`, `/v1/predict` and a session push: the first byte picks the
/// task (bits 0-1), the body kind (bits 2-3: JSON with `frames`, JSON with `frame`, multipart)
/// and whether a query string comes first (bit 4: up to the first newline).
pub fn task_body(data: &[u8]) {
    let (flags, rest) = split_first(data);
    let task = match flags & 3 {
        0 | 3 => TaskKind::Plan,
        1 => TaskKind::Reconstruct,
        _ => TaskKind::Predict,
    };
    let (query, body) = match flags & 16 {
        0 => ("", rest),
        _ => {
            let end = rest.iter().position(|b| *b == b'\n').unwrap_or(rest.len());
            (
                std::str::from_utf8(&rest[..end]).unwrap_or(""),
                rest.get(end + 1..).unwrap_or(&[]),
            )
        }
    };
    let _ = (|| -> Result<(), ApiError> {
        let uri: axum::http::Uri = format!("/v1/{}?{query}", task.name())
            .parse()
            .map_err(|_| ApiError::bad_request("query", "not a URI"))?;
        let (_, options) = tasks::query_options(task, &uri)?;
        let mut raw = match (flags >> 2) & 3 {
            0 => tasks::read_json(body, FramesKey::Frames)?,
            1 => tasks::read_json(body, FramesKey::Frame)?,
            _ => multipart(body)?,
        };
        raw.options = options;
        validate_all(task, vec![raw])
    })();
}

/// The boundary of the fuzzed multipart bodies.
pub const MULTIPART_BOUNDARY: &str = "fuzzboundary";

/// A multipart body through the handlers' own reader (axum's extractor, on a one-thread
/// runtime).
fn multipart(body: &[u8]) -> Result<RawRequest, ApiError> {
    thread_local! {
        static RUNTIME: tokio::runtime::Runtime = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("a current-thread runtime");
    }
    let request = axum::http::Request::builder()
        .method("POST")
        .uri("/v1/plan")
        .header(
            axum::http::header::CONTENT_TYPE,
            format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}"),
        )
        .body(axum::body::Body::from(body.to_vec()))
        .expect("a valid request");
    RUNTIME.with(|rt| rt.block_on(tasks::read_input(request, BODY_LIMIT, FramesKey::Frames)))
}

/// The `ego` field: the first byte (mod 4, plus 1) is the number of frames it goes with, the
/// rest its JSON text.
pub fn ego(data: &[u8]) {
    let (n, rest) = split_first(data);
    let text = String::from_utf8_lossy(rest).into_owned();
    let _ = parse_ego_json(&text);
    let raw = RawRequest {
        frames: (0..=n % 4)
            .map(|_| RawFrame::Decoded(image::RgbImage::new(2, 2)))
            .collect(),
        ego: RawEgo::Json(text),
        ..Default::default()
    };
    let _ = validate_all(TaskKind::Plan, vec![raw]);
}

/// A frame file (PNG, JPEG or anything else) decoded under [`LIMITS`]: its size from the
/// header checked first, then decoded, then resized as the model's preprocessing does.
pub fn image(data: &[u8]) {
    let raw = RawRequest {
        frames: vec![RawFrame::Encoded {
            name: "frame 0".into(),
            bytes: data.to_vec(),
        }],
        ..Default::default()
    };
    if let Ok(plan) = validate::<PlanRequest>(raw, &LIMITS) {
        let _ = plan.history.frames()[0].to_rgb8();
    }
}
