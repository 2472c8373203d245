//! The task endpoints `/v1/plan`, `/v1/reconstruct` and `/v1/predict`: request bodies
//! (multipart or JSON) in, JSON / npz / ply / png out.

use std::collections::HashMap;
use std::io::Cursor;
use std::time::Instant;

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Query, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine as _;
use serde_json::{json, Value};

use super::engine::{ModelInfo, Output, Task};
use super::error::{ApiError, ErrorKind};
use super::input::{prepare, EncodedFrame, RawEgo, RawInput};
use super::telemetry::STAGE_SECONDS;
use super::AppState;
use crate::export::{reconstruction_npz, reconstruction_ply};
use crate::pipeline::{FrameGeometry, SamplingOptions};

/// Most future frames one predict request may ask for.
pub const MAX_HORIZON: usize = 16;
/// Most Euler steps one request may ask for.
pub const MAX_STEPS: usize = 200;

pub async fn plan(State(state): State<AppState>, req: axum::extract::Request) -> Response {
    handle(state, req, Endpoint::Plan)
        .await
        .unwrap_or_else(IntoResponse::into_response)
}

pub async fn reconstruct(State(state): State<AppState>, req: axum::extract::Request) -> Response {
    handle(state, req, Endpoint::Reconstruct)
        .await
        .unwrap_or_else(IntoResponse::into_response)
}

pub async fn predict(State(state): State<AppState>, req: axum::extract::Request) -> Response {
    handle(state, req, Endpoint::Predict)
        .await
        .unwrap_or_else(IntoResponse::into_response)
}

#[derive(Clone, Copy)]
enum Endpoint {
    Plan,
    Reconstruct,
    Predict,
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Json,
    Npz,
    Ply,
    Png,
}

/// The query parameters of a task endpoint, checked against what the endpoint takes.
struct Params {
    format: Format,
    min_conf: Option<f32>,
    horizon: usize,
    sampling: SamplingOptions,
}

fn parse_params(endpoint: Endpoint, query: &HashMap<String, String>) -> Result<Params, ApiError> {
    let allowed: &[&str] = match endpoint {
        Endpoint::Plan => &["seed", "steps"],
        Endpoint::Reconstruct => &["format", "min_conf"],
        Endpoint::Predict => &["format", "horizon", "steps", "seed"],
    };
    if let Some(k) = query.keys().find(|k| !allowed.contains(&k.as_str())) {
        return Err(ApiError::bad_request(
            k,
            format!(
                "unknown query parameter `{k}` (this endpoint takes {})",
                allowed.join(", ")
            ),
        ));
    }
    let number = |name: &str| -> Result<Option<u64>, ApiError> {
        query
            .get(name)
            .map(|v| {
                v.trim().parse::<u64>().map_err(|_| {
                    ApiError::bad_request(
                        name,
                        format!("{name}: `{v}` is not a non-negative integer"),
                    )
                })
            })
            .transpose()
    };
    let in_range = |name: &str, v: Option<u64>, max: usize| -> Result<Option<usize>, ApiError> {
        match v {
            Some(v) if v == 0 || v as usize > max => Err(ApiError::unprocessable(
                name,
                format!("{name}: {v} is out of range (1 to {max})"),
            )),
            other => Ok(other.map(|v| v as usize)),
        }
    };
    let formats: &[(&str, Format)] = match endpoint {
        Endpoint::Plan => &[("json", Format::Json)],
        Endpoint::Reconstruct => &[
            ("json", Format::Json),
            ("npz", Format::Npz),
            ("ply", Format::Ply),
        ],
        Endpoint::Predict => &[("json", Format::Json), ("png", Format::Png)],
    };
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
                    format!("unknown format `{f}` (expected {})", names.join(" or ")),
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
                        format!("min_conf: `{v}` is not a finite number"),
                    )
                })
        })
        .transpose()?;
    let steps = in_range("steps", number("steps")?, MAX_STEPS)?;
    let horizon = in_range("horizon", number("horizon")?, MAX_HORIZON)?.unwrap_or(1);
    let sampling = SamplingOptions {
        seed: number("seed")?.unwrap_or(0),
        frame_steps: if matches!(endpoint, Endpoint::Predict) {
            steps
        } else {
            None
        },
        trajectory_steps: if matches!(endpoint, Endpoint::Plan) {
            steps
        } else {
            None
        },
    };
    Ok(Params {
        format,
        min_conf,
        horizon,
        sampling,
    })
}

async fn handle(
    state: AppState,
    req: axum::extract::Request,
    endpoint: Endpoint,
) -> Result<Response, ApiError> {
    let query = Query::<HashMap<String, String>>::try_from_uri(req.uri())
        .map_err(|e| ApiError::bad_request("query", format!("malformed query string: {e}")))?
        .0;
    let params = parse_params(endpoint, &query)?;
    let info = state.engine.ready_info()?.clone();
    let raw = read_input(req, state.body_limit).await?;
    let request = prepare(raw, params.sampling, info.clone()).await?;
    let task = match endpoint {
        Endpoint::Plan => Task::Plan,
        Endpoint::Reconstruct => Task::Reconstruct,
        Endpoint::Predict => Task::Predict {
            horizon: params.horizon,
        },
    };
    // The PLY colours come from the input frames, which the engine consumes.
    let frames = (params.format == Format::Ply).then(|| request.frames.clone());
    let output = state.engine.submit(task, request).await?;
    let start = Instant::now();
    let response = tokio::task::spawn_blocking(move || render(output, &params, frames, &info))
        .await
        .map_err(|e| ApiError::internal(format!("response encoding failed: {e}")))??;
    metrics::histogram!(STAGE_SECONDS, "stage" => "encode", "task" => task.name())
        .record(start.elapsed().as_secs_f64());
    Ok(response)
}

async fn read_input(req: axum::extract::Request, limit: usize) -> Result<RawInput, ApiError> {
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
        read_json(&bytes)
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
        Err(e) => {
            let mut source: Option<&(dyn std::error::Error + 'static)> = Some(&e);
            while let Some(s) = source {
                if s.is::<http_body_util::LengthLimitError>() {
                    return Err(too_large(limit));
                }
                source = s.source();
            }
            Err(ApiError::bad_request(
                "body",
                format!("could not read the body: {e}"),
            ))
        }
    }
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

async fn read_multipart(mut multipart: Multipart) -> Result<RawInput, ApiError> {
    let mut raw = RawInput::default();
    let part_error = |e: axum::extract::multipart::MultipartError| {
        if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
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
                raw.frames.push(EncodedFrame {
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
                return Err(ApiError::bad_request(
                    other,
                    format!("unknown multipart part `{other}` (expected frame, ego, command)"),
                ))
            }
        }
    }
    Ok(raw)
}

fn read_json(bytes: &[u8]) -> Result<RawInput, ApiError> {
    let value: Value = serde_json::from_slice(bytes)
        .map_err(|e| ApiError::bad_request("body", format!("the body is not valid JSON: {e}")))?;
    let Value::Object(map) = value else {
        return Err(ApiError::bad_request(
            "body",
            "the body must be a JSON object",
        ));
    };
    let mut raw = RawInput::default();
    for (key, value) in map {
        match key.as_str() {
            "frames" => {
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
                    let bytes = BASE64.decode(text.trim()).map_err(|e| {
                        ApiError::bad_request("frames", format!("frames[{i}]: not base64 ({e})"))
                    })?;
                    raw.frames.push(EncodedFrame {
                        name: format!("frame {i}"),
                        bytes,
                    });
                }
            }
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
                return Err(ApiError::bad_request(
                    other,
                    format!("unknown field `{other}` (expected frames, ego, command)"),
                ))
            }
        }
    }
    Ok(raw)
}

/// `{"shape", "dtype": "float32", "data_b64"}` of little-endian values.
pub fn tensor_json(shape: &[usize], values: &[f32]) -> Value {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    json!({"shape": shape, "dtype": "float32", "data_b64": BASE64.encode(bytes)})
}

fn model_json(info: &ModelInfo) -> Value {
    json!({"name": info.name, "preset": info.preset, "trained": info.trained})
}

fn geometry_json(g: &FrameGeometry) -> Value {
    let (h, w) = (g.height, g.width);
    json!({
        "depth": tensor_json(&[h, w], &g.depth),
        "depth_conf": tensor_json(&[h, w], &g.depth_conf),
        "points": tensor_json(&[h, w, 3], &g.points),
        "points_conf": tensor_json(&[h, w], &g.points_conf),
    })
}

fn png_bytes(image: &image::RgbImage) -> Result<Vec<u8>, ApiError> {
    let mut out = Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| ApiError::internal(format!("PNG encoding failed: {e}")))?;
    Ok(out.into_inner())
}

fn binary(bytes: Vec<u8>, content_type: &'static str, file: &'static str) -> Response {
    let mut response = Body::from(bytes).into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_str(&format!("attachment; filename=\"{file}\""))
            .expect("a plain ASCII header value"),
    );
    response
}

fn render(
    output: Output,
    params: &Params,
    frames: Option<Vec<image::RgbImage>>,
    info: &ModelInfo,
) -> Result<Response, ApiError> {
    let library = |e: crate::Error| ApiError::from_library(e, None);
    Ok(match output {
        Output::Plan(plan) => {
            Json(json!({"trajectory": plan.trajectory, "model": model_json(info)})).into_response()
        }
        Output::Reconstruct(rec) => match params.format {
            Format::Npz => binary(
                reconstruction_npz(&rec).map_err(library)?,
                "application/octet-stream",
                "reconstruction.npz",
            ),
            Format::Ply => binary(
                reconstruction_ply(&rec, frames.as_deref().unwrap_or(&[]), params.min_conf)
                    .map_err(library)?,
                "application/octet-stream",
                "reconstruction.ply",
            ),
            _ => {
                let n = rec.frames.len();
                let (h, w) = (rec.frames[0].height, rec.frames[0].width);
                let cat = |f: fn(&FrameGeometry) -> &Vec<f32>| -> Vec<f32> {
                    rec.frames
                        .iter()
                        .flat_map(|g| f(g).iter().copied())
                        .collect()
                };
                let poses: Vec<f32> = rec.ego_poses.iter().flatten().copied().collect();
                Json(json!({
                    "depth": tensor_json(&[n, h, w], &cat(|g| &g.depth)),
                    "depth_conf": tensor_json(&[n, h, w], &cat(|g| &g.depth_conf)),
                    "points": tensor_json(&[n, h, w, 3], &cat(|g| &g.points)),
                    "points_conf": tensor_json(&[n, h, w], &cat(|g| &g.points_conf)),
                    "ego_poses": tensor_json(&[n, 3], &poses),
                    "model": model_json(info),
                }))
                .into_response()
            }
        },
        Output::Predict(pred) => {
            let images = pred
                .frames
                .iter()
                .map(|f| {
                    f.image.to_image().ok_or_else(|| {
                        ApiError::internal("a predicted image has an inconsistent size")
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            if params.format == Format::Png {
                let first = images
                    .first()
                    .ok_or_else(|| ApiError::internal("no predicted frame"))?;
                let mut response = Body::from(png_bytes(first)?).into_response();
                response
                    .headers_mut()
                    .insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
                return Ok(response);
            }
            let frames = pred
                .frames
                .iter()
                .zip(&images)
                .map(|(f, image)| {
                    let mut v = geometry_json(&f.geometry);
                    v["png_b64"] = json!(BASE64.encode(png_bytes(image)?));
                    v["ego_pose"] = json!(f.ego_pose);
                    v["latent"] = tensor_json(&f.latent_shape, &f.latent);
                    Ok(v)
                })
                .collect::<Result<Vec<_>, ApiError>>()?;
            Json(
                json!({"frames": frames, "trajectory": pred.trajectory, "model": model_json(info)}),
            )
            .into_response()
        }
    })
}
