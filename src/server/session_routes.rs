//! `/v1/sessions`: streaming driving sessions over HTTP (see [`super::sessions`]).

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};

use super::error::ApiError;
use super::sessions::{push, ttl_from_secs, EndReason, Include};
use super::tasks::{query_options, read_input, FramesKey};
use super::telemetry::REQUEST_SECONDS;
use super::wire;
use super::AppState;
use unidwm_runtime::request::{parse_command, quote, TaskKind};

/// `POST /v1/sessions` with an optional `{"command": "...", "ttl_s": N}`: 201 with the id.
#[utoipa::path(
    post, path = "/v1/sessions", tag = "sessions",
    request_body(content((wire::SessionOptions = "application/json")), description = "Optional"),
    responses((status = 201, description = "The new session", body = wire::SessionCreated), wire::TaskErrors)
)]
pub async fn create(State(state): State<AppState>, body: Bytes) -> Result<Response, ApiError> {
    let engine = state.engine()?;
    let options: Value = if body.iter().all(u8::is_ascii_whitespace) {
        json!({})
    } else {
        serde_json::from_slice(&body).map_err(|e| {
            ApiError::bad_request("body", format!("the body is not valid JSON: {e}"))
        })?
    };
    let Value::Object(map) = options else {
        return Err(ApiError::bad_request(
            "body",
            "the body must be a JSON object",
        ));
    };
    let mut command = None;
    let mut ttl = None;
    for (key, value) in map {
        match (key.as_str(), value) {
            ("command", Value::String(s)) => command = Some(s),
            ("command", Value::Null) => {}
            ("ttl_s", Value::Number(n)) => {
                ttl = Some(ttl_from_secs("ttl_s", n.as_f64().unwrap_or(f64::NAN))?)
            }
            ("ttl_s", Value::Null) => {}
            ("command" | "ttl_s", other) => {
                return Err(ApiError::bad_request(
                    &key,
                    format!("{key}: unexpected value {}", quote(&other.to_string())),
                ))
            }
            (other, _) => {
                let other = quote(other);
                return Err(ApiError::bad_request(
                    &other,
                    format!("unknown field `{other}` (expected command, ttl_s)"),
                ));
            }
        }
    }
    let command = parse_command(command.as_deref())?;
    let created = state.sessions.create(command, ttl)?;
    let body = wire::SessionCreated {
        session_id: created.id,
        window: engine.info().history_frames,
        expires_in_s: created.ttl.as_secs_f64(),
    };
    Ok((StatusCode::CREATED, Json(body)).into_response())
}

/// `GET /v1/sessions/{id}`.
#[utoipa::path(
    get, path = "/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path)),
    responses((status = 200, description = "The session", body = wire::SessionState), wire::TaskErrors, wire::NotFound)
)]
pub async fn describe(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<wire::SessionState>, ApiError> {
    let session = state.sessions.get(&id)?;
    let s = session.lock().await;
    Ok(Json(wire::SessionState {
        frames_in_window: s.frames_in_window(),
        expires_in_s: s.expires_in().as_secs_f64(),
        frame_size: s
            .frame_size()
            .map(|(width, height)| wire::FrameSize { width, height }),
    }))
}

/// `DELETE /v1/sessions/{id}`: 204.
#[utoipa::path(
    delete, path = "/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path)),
    responses((status = 204, description = "Closed"), wire::TaskErrors, wire::NotFound)
)]
pub async fn delete(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if state.sessions.remove(&id, EndReason::Closed) {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(state.sessions.get(&id).err().map_or_else(
            || ApiError::internal("a session reappeared while it was being deleted"),
            ApiError::from,
        ))
    }
}

/// `POST /v1/sessions/{id}/frames`: one frame (multipart `frame` part or JSON `frame`), its
/// optional `ego` and `command`; query `steps`, `seed`, `include=depth|points`.
#[utoipa::path(
    post, path = "/v1/sessions/{id}/frames", tag = "sessions",
    params(("id" = String, Path), wire::PushQuery),
    request_body(content(
        (wire::TaskForm = "multipart/form-data"),
        (wire::PushJson = "application/json"),
    )),
    responses((status = 200, description = "The plan of the window", body = wire::SessionPushReply), wire::TaskErrors, wire::NotFound)
)]
pub async fn push_frame(
    State(state): State<AppState>,
    Path(id): Path<String>,
    req: axum::extract::Request,
) -> Result<Response, ApiError> {
    let start = Instant::now();
    let (_, options) = query_options(TaskKind::SessionFrame, req.uri())?;
    let engine = state.engine()?;
    let session = state.sessions.get(&id)?;
    let mut raw = read_input(req, state.body_limit, FramesKey::Frame).await?;
    raw.options = options;
    let pushed = push(engine, &session, raw).await?;
    let mut body = wire::SessionPushReply {
        trajectory: (&pushed.plan.trajectory).into(),
        frames_in_window: pushed.frames_in_window,
        model: engine.info().into(),
        depth: None,
        depth_conf: None,
        points: None,
        points_conf: None,
    };
    if let Some(g) = &pushed.geometry {
        let (h, w) = (g.height, g.width);
        let tensor = |channels: usize, v: &[f32]| {
            let shape: &[usize] = if channels == 1 {
                &[1, h, w]
            } else {
                &[1, h, w, 3]
            };
            Some(wire::Tensor::new(shape, v))
        };
        match pushed.include {
            Include::Depth => {
                body.depth = tensor(1, &g.depth);
                body.depth_conf = tensor(1, &g.depth_conf);
            }
            Include::Points => {
                body.points = tensor(3, &g.points);
                body.points_conf = tensor(1, &g.points_conf);
            }
            Include::Nothing => {}
        }
    }
    metrics::histogram!(REQUEST_SECONDS, "endpoint" => "session_frame")
        .record(start.elapsed().as_secs_f64());
    Ok(Json(body).into_response())
}
