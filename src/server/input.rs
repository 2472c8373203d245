//! Request inputs from every protocol (multipart, JSON, gRPC, OIP tensors) into a validated
//! [`Request`]: the same checks and the same error fields whatever the transport.

use std::time::Instant;

use image::RgbImage;
use rayon::prelude::*;

use super::engine::ModelInfo;
use super::error::ApiError;
use super::telemetry::STAGE_SECONDS;
use crate::image_input::decode_image;
use crate::pipeline::{DrivingCommand, EgoInput, Request, SamplingOptions};

/// An encoded frame (PNG or JPEG) with the name errors call it by.
pub struct EncodedFrame {
    pub name: String,
    pub bytes: Vec<u8>,
}

/// The `ego` of a request before checking.
#[derive(Default)]
pub enum RawEgo {
    #[default]
    Absent,
    /// JSON text (multipart part, JSON body field).
    Json(String),
    /// Already structured (gRPC, OIP tensors).
    Given(EgoInput),
}

/// A request before decoding: what every transport extracts.
#[derive(Default)]
pub struct RawInput {
    pub frames: Vec<EncodedFrame>,
    pub ego: RawEgo,
    pub command: Option<String>,
}

/// Decodes and checks a request on the blocking pool (off the async threads and the engine).
pub async fn prepare(
    raw: RawInput,
    sampling: SamplingOptions,
    info: ModelInfo,
) -> Result<Request, ApiError> {
    let start = Instant::now();
    let request = tokio::task::spawn_blocking(move || {
        let command = parse_command(raw.command.as_deref())?;
        let ego = match raw.ego {
            RawEgo::Absent => EgoInput::default(),
            RawEgo::Json(text) if text.trim().is_empty() => EgoInput::default(),
            RawEgo::Json(text) => parse_ego_json(&text)?,
            RawEgo::Given(ego) => ego,
        };
        let frames = decode_frames(&raw.frames)?;
        validate(frames, ego, command, sampling, &info)
    })
    .await
    .map_err(|e| ApiError::internal(format!("frame decoding failed: {e}")))??;
    metrics::histogram!(STAGE_SECONDS, "stage" => "decode").record(start.elapsed().as_secs_f64());
    Ok(request)
}

/// Decodes the frames in parallel (on the blocking pool, off the engine thread).
pub fn decode_frames(frames: &[EncodedFrame]) -> Result<Vec<RgbImage>, ApiError> {
    frames
        .par_iter()
        .map(|f| {
            decode_image(&f.bytes, &f.name).map_err(|e| ApiError::from_library(e, Some("frame")))
        })
        .collect()
}

/// Parses the `ego` field's JSON text.
pub fn parse_ego_json(text: &str) -> Result<EgoInput, ApiError> {
    if serde_json::from_str::<serde_json::Value>(text).is_err() {
        return Err(ApiError::bad_request(
            "ego",
            format!("ego: not valid JSON: `{}`", clip(text)),
        ));
    }
    EgoInput::from_json(text, "ego").map_err(|e| ApiError::from_library(e, Some("ego")))
}

/// Parses the `command` field; empty means `unknown`.
pub fn parse_command(text: Option<&str>) -> Result<DrivingCommand, ApiError> {
    match text.map(str::trim) {
        None | Some("") => Ok(DrivingCommand::Unknown),
        Some(t) => t
            .parse()
            .map_err(|e: crate::Error| ApiError::bad_request("command", e.to_string())),
    }
}

/// Checks a request against the model before it is queued, naming the field at fault.
pub fn validate(
    frames: Vec<RgbImage>,
    ego: EgoInput,
    command: DrivingCommand,
    sampling: SamplingOptions,
    info: &ModelInfo,
) -> Result<Request, ApiError> {
    let n = frames.len();
    if n == 0 || n > info.history_frames {
        return Err(ApiError::unprocessable(
            "frames",
            format!(
                "{n} frames given; the model takes 1 to {} history frames, oldest first",
                info.history_frames
            ),
        ));
    }
    let first = frames[0].dimensions();
    if let Some((i, f)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.dimensions() != first)
    {
        return Err(ApiError::unprocessable(
            "frames",
            format!(
                "frames differ in size: frame 0 is {}x{}, frame {i} is {}x{} (width x height)",
                first.0,
                first.1,
                f.width(),
                f.height()
            ),
        ));
    }
    let statuses = match &ego {
        EgoInput::One(s) => vec![*s],
        EgoInput::PerFrame(v) if v.len() == n => v.clone(),
        EgoInput::PerFrame(v) => {
            return Err(ApiError::unprocessable(
                "ego",
                format!(
                "ego: {} statuses for {n} frames (give one object, or a list with one per frame)",
                v.len()
            ),
            ))
        }
    };
    for (i, s) in statuses.iter().enumerate() {
        if s.velocity
            .iter()
            .chain(&s.acceleration)
            .any(|v| !v.is_finite())
        {
            return Err(ApiError::unprocessable(
                "ego",
                format!("ego: status {i} has a NaN or infinite value"),
            ));
        }
    }
    Ok(Request {
        frames,
        ego,
        command,
        sampling,
    })
}

fn clip(text: &str) -> String {
    let mut s: String = text.chars().take(60).collect();
    if s.len() < text.len() {
        s.push_str("...");
    }
    s
}
