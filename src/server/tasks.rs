//! The task endpoints `/v1/plan`, `/v1/reconstruct` and `/v1/predict`: request bodies
//! (multipart or JSON) in, JSON / npz / ply / png out.

use std::collections::HashMap;
use std::time::Instant;

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Query, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine as _;
use serde_json::Value;

use super::engine::ModelInfo;
use super::error::{ApiError, ErrorKind};
use super::input::validated;
use super::telemetry::STAGE_SECONDS;
use super::{wire, AppState};
use unidwm_runtime::export::{png_bytes, reconstruction_npz, reconstruction_ply};
use unidwm_runtime::pipeline::{FrameGeometry, PredictResponse, ReconstructResponse};
use unidwm_runtime::request::{
    PlanRequest, PredictRequest, RawEgo, RawFrame, RawNumber, RawOptions, RawRequest,
    ReconstructRequest, TaskKind,
};

/// Plan: 8 poses at 0.5 s in the current ego frame.
#[utoipa::path(
    post, path = "/v1/plan", tag = "tasks", params(wire::PlanQuery),
    request_body(content(
        (wire::TaskForm = "multipart/form-data"),
        (wire::TaskJson = "application/json"),
    )),
    responses((status = 200, description = "The planned trajectory", body = wire::PlanReply), wire::TaskErrors)
)]
pub async fn plan(
    State(state): State<AppState>,
    req: axum::extract::Request,
) -> Result<Response, ApiError> {
    let (_, raw) = accept(&state, req, TaskKind::Plan).await?;
    let engine = state.engine()?;
    let request: PlanRequest = validated(raw, engine.limits()).await?;
    let plan = engine.submit(request).await?;
    let info = engine.info().clone();
    let reply = wire::PlanReply {
        trajectory: (&plan.trajectory).into(),
        model: (&info).into(),
    };
    rendered("plan", move || Ok(Json(reply).into_response())).await
}

/// Depth, point maps, confidences and ego poses of every input frame.
#[utoipa::path(
    post, path = "/v1/reconstruct", tag = "tasks", params(wire::ReconstructQuery),
    request_body(content(
        (wire::TaskForm = "multipart/form-data"),
        (wire::TaskJson = "application/json"),
    )),
    responses(
        (status = 200, description = "JSON tensors, or an .npz / binary .ply file", content(
            (wire::ReconstructReply = "application/json"),
            (String = "application/octet-stream"),
        )),
        wire::TaskErrors
    )
)]
pub async fn reconstruct(
    State(state): State<AppState>,
    req: axum::extract::Request,
) -> Result<Response, ApiError> {
    let (params, raw) = accept(&state, req, TaskKind::Reconstruct).await?;
    let engine = state.engine()?;
    let request: ReconstructRequest = validated(raw, engine.limits()).await?;
    // The PLY colours come from the input frames, which the engine consumes.
    let frames = (params.format == Format::Ply).then(|| request.history.frames().to_vec());
    let rec = engine.submit(request).await?;
    let info = engine.info().clone();
    rendered("reconstruct", move || {
        render_reconstruction(&rec, &params, frames, &info)
    })
    .await
}

/// The next frames with their geometry, and the trajectory.
#[utoipa::path(
    post, path = "/v1/predict", tag = "tasks", params(wire::PredictQuery),
    request_body(content(
        (wire::TaskForm = "multipart/form-data"),
        (wire::TaskJson = "application/json"),
    )),
    responses(
        (status = 200, description = "JSON, or the first predicted frame as a PNG", content(
            (wire::PredictReply = "application/json"),
            (String = "image/png"),
        )),
        wire::TaskErrors
    )
)]
pub async fn predict(
    State(state): State<AppState>,
    req: axum::extract::Request,
) -> Result<Response, ApiError> {
    let (params, raw) = accept(&state, req, TaskKind::Predict).await?;
    let engine = state.engine()?;
    let request: PredictRequest = validated(raw, engine.limits()).await?;
    let pred = engine.submit(request).await?;
    let info = engine.info().clone();
    rendered("predict", move || render_prediction(&pred, &params, &info)).await
}

/// Encodes a response on the blocking pool (PNG, npz and base64 are CPU work).
async fn rendered(
    task: &'static str,
    render: impl FnOnce() -> Result<Response, ApiError> + Send + 'static,
) -> Result<Response, ApiError> {
    let start = Instant::now();
    let response = tokio::task::spawn_blocking(render)
        .await
        .map_err(|e| ApiError::internal(format!("response encoding failed: {e}")))??;
    metrics::histogram!(STAGE_SECONDS, "stage" => "encode", "task" => task)
        .record(start.elapsed().as_secs_f64());
    Ok(response)
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Json,
    Npz,
    Ply,
    Png,
}

impl Format {
    /// The formats an endpoint answers in, by query name.
    fn of(task: TaskKind) -> &'static [(&'static str, Format)] {
        match task {
            TaskKind::Plan | TaskKind::SessionFrame => &[("json", Format::Json)],
            TaskKind::Reconstruct => &[
                ("json", Format::Json),
                ("npz", Format::Npz),
                ("ply", Format::Ply),
            ],
            TaskKind::Predict => &[("json", Format::Json), ("png", Format::Png)],
        }
    }
}

/// How an endpoint renders its answer (the query's HTTP-only parameters).
pub(super) struct RenderOptions {
    format: Format,
    min_conf: Option<f32>,
}

/// The query (checked against what the endpoint takes) and the body of a task request.
async fn accept(
    state: &AppState,
    req: axum::extract::Request,
    task: TaskKind,
) -> Result<(RenderOptions, RawRequest), ApiError> {
    let (render, options) = query_options(task, req.uri())?;
    state.engine()?;
    let mut raw = read_input(req, state.body_limit, FramesKey::Frames).await?;
    raw.options = options;
    Ok((render, raw))
}

/// The query string of a task request, checked against what the endpoint takes.
pub(super) fn query_options(
    task: TaskKind,
    uri: &axum::http::Uri,
) -> Result<(RenderOptions, RawOptions), ApiError> {
    let query = Query::<HashMap<String, String>>::try_from_uri(uri)
        .map_err(|e| ApiError::bad_request("query", format!("malformed query string: {e}")))?
        .0;
    parse_query(task, &query)
}

fn parse_query(
    task: TaskKind,
    query: &HashMap<String, String>,
) -> Result<(RenderOptions, RawOptions), ApiError> {
    let rendering: &[&str] = match task {
        TaskKind::Plan | TaskKind::SessionFrame => &[],
        TaskKind::Reconstruct => &["format", "min_conf"],
        TaskKind::Predict => &["format"],
    };
    let allowed: Vec<&str> = task.options().iter().chain(rendering).copied().collect();
    if let Some(k) = query.keys().find(|k| !allowed.contains(&k.as_str())) {
        return Err(ApiError::bad_request(
            &unidwm_runtime::request::quote(k),
            format!(
                "unknown query parameter `{}` (this endpoint takes {})",
                unidwm_runtime::request::quote(k),
                allowed.join(", ")
            ),
        ));
    }
    let formats = Format::of(task);
    let format = match query.get("format") {
        None => Format::Json,
        Some(f) => formats
            .iter()
            .find(|(name, _)| name.eq_ignore_ascii_case(f.trim()))
            .map(|(_, format)| *format)
            .ok_or_else(|| {
                let names: Vec<&str> = formats.iter().map(|(n, _)| *n).collect();
                ApiError::bad_request(
                    "format",
                    format!(
                        "unknown format `{}` (expected {})",
                        unidwm_runtime::request::quote(f),
                        names.join(" or ")
                    ),
                )
            })?,
    };
    let min_conf = query
        .get("min_conf")
        .map(|v| {
            v.trim()
                .parse::<f32>()
                .ok()
                .filter(|c| c.is_finite())
                .ok_or_else(|| {
                    ApiError::bad_request(
                        "min_conf",
                        format!(
                            "min_conf: `{}` is not a finite number",
                            unidwm_runtime::request::quote(v)
                        ),
                    )
                })
        })
        .transpose()?;
    let text = |name: &str| query.get(name).map(|v| RawNumber::Text(v.clone()));
    let options = RawOptions {
        horizon: text("horizon"),
        steps: text("steps"),
        seed: text("seed"),
        include: query.get("include").cloned(),
        render: query.get("render").cloned(),
    };
    Ok((RenderOptions { format, min_conf }, options))
}

/// What a JSON body names its frames: a task's `frames` list, or a session push's one `frame`.
#[derive(Clone, Copy, PartialEq)]
pub(super) enum FramesKey {
    Frames,
    Frame,
}

pub(super) async fn read_input(
    req: axum::extract::Request,
    limit: usize,
    key: FramesKey,
) -> Result<RawRequest, ApiError> {
    let content_type = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    if content_type.starts_with("multipart/form-data") {
        let multipart = Multipart::from_request(req, &())
            .await
            .map_err(|e| ApiError::bad_request("body", e.body_text()))?;
        read_multipart(multipart).await
    } else if content_type.starts_with("application/json") || content_type.is_empty() {
        let bytes = read_body(req.into_body(), limit).await?;
        read_json(&bytes, key)
    } else {
        Err(ApiError::bad_request(
            "content-type",
            format!("unsupported content type `{content_type}` (use multipart/form-data or application/json)"),
        ))
    }
}

/// The whole body, or 413 past the limit.
pub async fn read_body(body: Body, limit: usize) -> Result<Vec<u8>, ApiError> {
    match axum::body::to_bytes(body, limit).await {
        Ok(bytes) => Ok(bytes.to_vec()),
        Err(e) => Err(body_error(&e, limit).unwrap_or_else(|| {
            ApiError::bad_request("body", format!("could not read the body: {e}"))
        })),
    }
}

/// A body read that failed for a limit: over the size (413), past the deadline (408), or cut
/// off by shutdown (503).
fn body_error(e: &(dyn std::error::Error + 'static), limit: usize) -> Option<ApiError> {
    let mut source = Some(e);
    while let Some(s) = source {
        if s.is::<http_body_util::LengthLimitError>() {
            return Some(too_large(limit));
        }
        if s.is::<super::listener::ShuttingDown>() {
            return Some(ApiError::new(
                ErrorKind::Unavailable,
                Some("body"),
                "the server is shutting down; the request body had not arrived",
            ));
        }
        if s.is::<tower_http::timeout::TimeoutError>() {
            return Some(ApiError::new(
                ErrorKind::RequestTimeout,
                Some("body"),
                "the request body did not arrive within the server's deadline (--body-timeout-s)",
            ));
        }
        source = s.source();
    }
    None
}

pub fn too_large(limit: usize) -> ApiError {
    ApiError::new(
        ErrorKind::PayloadTooLarge,
        Some("body"),
        format!(
            "the request body is over the server's {} MiB limit (--body-limit-mb)",
            limit >> 20
        ),
    )
}

async fn read_multipart(mut multipart: Multipart) -> Result<RawRequest, ApiError> {
    let mut raw = RawRequest::default();
    let part_error = |e: axum::extract::multipart::MultipartError| {
        if let Some(limit) = body_error(&e, usize::MAX) {
            limit
        } else if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(ErrorKind::PayloadTooLarge, Some("body"), e.body_text())
        } else {
            ApiError::bad_request(
                "body",
                format!("malformed multipart body: {}", e.body_text()),
            )
        }
    };
    while let Some(field) = multipart.next_field().await.map_err(part_error)? {
        let name = field.name().unwrap_or("").to_string();
        match name.as_str() {
            "frame" => {
                let index = raw.frames.len();
                let label = match field.file_name() {
                    Some(file) => format!("frame {index} ({file})"),
                    None => format!("frame {index}"),
                };
                let bytes = field.bytes().await.map_err(part_error)?;
                raw.frames.push(RawFrame::Encoded {
                    name: label,
                    bytes: bytes.to_vec(),
                });
            }
            "ego" | "command" => {
                let text = field.text().await.map_err(part_error)?;
                if name == "ego" {
                    raw.ego = RawEgo::Json(text);
                } else {
                    raw.command = Some(text);
                }
            }
            other => {
                let other = unidwm_runtime::request::quote(other);
                return Err(ApiError::bad_request(
                    &other,
                    format!("unknown multipart part `{other}` (expected frame, ego, command)"),
                ));
            }
        }
    }
    Ok(raw)
}

fn base64_frame(field: &str, text: &str, index: usize) -> Result<RawFrame, ApiError> {
    let bytes = BASE64
        .decode(text.trim())
        .map_err(|e| ApiError::bad_request(field, format!("{field}: not base64 ({e})")))?;
    Ok(RawFrame::Encoded {
        name: format!("frame {index}"),
        bytes,
    })
}

pub(super) fn read_json(bytes: &[u8], frames_key: FramesKey) -> Result<RawRequest, ApiError> {
    let value: Value = serde_json::from_slice(bytes)
        .map_err(|e| ApiError::bad_request("body", format!("the body is not valid JSON: {e}")))?;
    let Value::Object(map) = value else {
        return Err(ApiError::bad_request(
            "body",
            "the body must be a JSON object",
        ));
    };
    let mut raw = RawRequest::default();
    for (key, value) in map {
        match key.as_str() {
            "frame" if frames_key == FramesKey::Frame => {
                let Value::String(text) = value else {
                    return Err(ApiError::bad_request(
                        "frame",
                        "frame: expected a base64 PNG or JPEG string",
                    ));
                };
                raw.frames.push(base64_frame("frame", &text, 0)?);
            }
            "frames" if frames_key == FramesKey::Frames => {
                let Value::Array(items) = value else {
                    return Err(ApiError::bad_request(
                        "frames",
                        "frames: expected a list of base64 PNG or JPEG strings",
                    ));
                };
                for (i, item) in items.into_iter().enumerate() {
                    let Value::String(text) = item else {
                        return Err(ApiError::bad_request(
                            "frames",
                            format!("frames[{i}]: expected a base64 string"),
                        ));
                    };
                    raw.frames
                        .push(base64_frame(&format!("frames[{i}]"), &text, i).map_err(
                            |mut e| {
                                e.field = Some("frames".into());
                                e
                            },
                        )?);
                }
            }
            "ego" if value.is_null() => {}
            "ego" => raw.ego = RawEgo::Json(value.to_string()),
            "command" => match value {
                Value::String(s) => raw.command = Some(s),
                Value::Null => {}
                other => {
                    return Err(ApiError::bad_request(
                        "command",
                        format!("command: expected a string, got {other}"),
                    ))
                }
            },
            other => {
                let other = unidwm_runtime::request::quote(other);
                let expected = match frames_key {
                    FramesKey::Frames => "frames",
                    FramesKey::Frame => "frame",
                };
                return Err(ApiError::bad_request(
                    &other,
                    format!("unknown field `{other}` (expected {expected}, ego, command)"),
                ));
            }
        }
    }
    Ok(raw)
}

fn binary(bytes: Vec<u8>, content_type: &'static str, file: Option<&'static str>) -> Response {
    let mut response = Body::from(bytes).into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    if let Some(file) = file {
        headers.insert(
            header::CONTENT_DISPOSITION,
            HeaderValue::from_str(&format!("attachment; filename=\"{file}\""))
                .expect("a plain ASCII header value"),
        );
    }
    response
}

fn render_reconstruction(
    rec: &ReconstructResponse,
    params: &RenderOptions,
    frames: Option<Vec<unidwm_models::image_input::ModelFrame>>,
    info: &ModelInfo,
) -> Result<Response, ApiError> {
    Ok(match params.format {
        Format::Npz => binary(
            reconstruction_npz(rec).map_err(ApiError::from_library)?,
            "application/octet-stream",
            Some("reconstruction.npz"),
        ),
        Format::Ply => binary(
            reconstruction_ply(rec, frames.as_deref().unwrap_or(&[]), params.min_conf)
                .map_err(ApiError::from_library)?,
            "application/octet-stream",
            Some("reconstruction.ply"),
        ),
        Format::Json | Format::Png => {
            let n = rec.frames.len();
            let (h, w) = (rec.frames[0].height, rec.frames[0].width);
            let cat = |f: fn(&FrameGeometry) -> &Vec<f32>| -> Vec<f32> {
                rec.frames
                    .iter()
                    .flat_map(|g| f(g).iter().copied())
                    .collect()
            };
            let poses: Vec<f32> = rec.ego_poses.iter().flatten().copied().collect();
            Json(wire::ReconstructReply {
                depth: wire::Tensor::new(&[n, h, w], &cat(|g| &g.depth)),
                depth_conf: wire::Tensor::new(&[n, h, w], &cat(|g| &g.depth_conf)),
                points: wire::Tensor::new(&[n, h, w, 3], &cat(|g| &g.points)),
                points_conf: wire::Tensor::new(&[n, h, w], &cat(|g| &g.points_conf)),
                ego_poses: wire::Tensor::new(&[n, 3], &poses),
                model: info.into(),
            })
            .into_response()
        }
    })
}

fn render_prediction(
    pred: &PredictResponse,
    params: &RenderOptions,
    info: &ModelInfo,
) -> Result<Response, ApiError> {
    let pngs =
        pred.frames
            .iter()
            .map(|f| {
                let image = f.image.to_image().ok_or_else(|| {
                    ApiError::internal("a predicted image has an inconsistent size")
                })?;
                png_bytes(&image).map_err(ApiError::from_library)
            })
            .collect::<Result<Vec<_>, _>>()?;
    if params.format == Format::Png {
        let first = pngs
            .into_iter()
            .next()
            .ok_or_else(|| ApiError::internal("no predicted frame"))?;
        return Ok(binary(first, "image/png", None));
    }
    let frames = pred
        .frames
        .iter()
        .zip(&pngs)
        .map(|(f, png)| {
            let latent = wire::Tensor::new(&f.latent_shape, &f.latent);
            wire::PredictedFrame::new(&f.geometry, png, f.ego_pose, latent)
        })
        .collect();
    Ok(Json(wire::PredictReply {
        frames,
        trajectory: (&pred.trajectory).into(),
        model: info.into(),
    })
    .into_response())
}
