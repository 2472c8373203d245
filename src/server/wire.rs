//! The HTTP API's JSON bodies as types: the handlers serialise these, and the OpenAPI document
//! (`/openapi.json`) is generated from the same types, so the two cannot drift apart.

use base64::engine::general_purpose::STANDARD as BASE64;
use base64::Engine as _;
use serde::Serialize;
use utoipa::{IntoParams, ToSchema};

use super::engine::ModelInfo;
use unidwm_core::domain::Pose;
use unidwm_runtime::export::f32_le_bytes;
use unidwm_runtime::pipeline::{FrameGeometry, Trajectory};

/// A float32 tensor: row-major little-endian values, base64.
#[derive(Serialize, ToSchema)]
pub struct Tensor {
    pub shape: Vec<usize>,
    /// Always `float32`.
    pub dtype: &'static str,
    pub data_b64: String,
}

impl Tensor {
    pub fn new(shape: &[usize], values: &[f32]) -> Self {
        Self {
            shape: shape.to_vec(),
            dtype: "float32",
            data_b64: BASE64.encode(f32_le_bytes(values)),
        }
    }
}

/// The served model, in every task answer.
#[derive(Serialize, ToSchema)]
pub struct Model {
    pub name: String,
    pub preset: String,
    /// False for `unidwm init` weights: outputs are then not meaningful.
    pub trained: bool,
}

impl From<&ModelInfo> for Model {
    fn from(info: &ModelInfo) -> Self {
        Self {
            name: info.name.clone(),
            preset: info.preset.clone(),
            trained: info.trained,
        }
    }
}

/// `poses[i]` = `[x forward, y left, heading rad]` at `(i + 1) * interval_s`, in the current
/// ego frame.
#[derive(Serialize, ToSchema)]
pub struct Plan {
    #[schema(value_type = Vec<[f32; 3]>)]
    pub poses: Vec<Pose>,
    pub interval_s: f32,
    /// Present when the model checks its plans against its own depth (a `plan_guard` section
    /// in its config, as the shipped default has).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub guard: Option<PlanGuard>,
}

/// What the plan guard found on the plan's path in the newest frame's predicted depth.
#[derive(Serialize, ToSchema)]
pub struct PlanGuard {
    /// Distance along the path from the ego's front to the first obstacle, metres; null when
    /// nothing stands on the path.
    pub obstacle_m: Option<f32>,
    /// Whether the plan was slowed to stop short of it (its path kept).
    pub braked: bool,
}

impl From<&Trajectory> for Plan {
    fn from(t: &Trajectory) -> Self {
        Self {
            poses: t.poses.clone(),
            interval_s: t.interval_s,
            guard: t.guard.map(|g| PlanGuard {
                obstacle_m: g.obstacle_m,
                braked: g.braked,
            }),
        }
    }
}

/// `POST /v1/plan`.
#[derive(Serialize, ToSchema)]
pub struct PlanReply {
    pub trajectory: Plan,
    pub model: Model,
}

/// `POST /v1/reconstruct?format=json`: every input frame, at the model's input size.
#[derive(Serialize, ToSchema)]
pub struct ReconstructReply {
    /// `[n, H, W]`, metres.
    pub depth: Tensor,
    pub depth_conf: Tensor,
    /// `[n, H, W, 3]`, camera frame.
    pub points: Tensor,
    pub points_conf: Tensor,
    /// `[n, 3]`: `(x, y, heading)` of each frame in the current ego frame.
    pub ego_poses: Tensor,
    pub model: Model,
}

/// One predicted frame.
#[derive(Serialize, ToSchema)]
pub struct PredictedFrame {
    /// `[H, W]`.
    pub depth: Tensor,
    pub depth_conf: Tensor,
    /// `[H, W, 3]`.
    pub points: Tensor,
    pub points_conf: Tensor,
    /// The frame as a PNG, base64.
    pub png_b64: String,
    #[schema(value_type = [f32; 3])]
    pub ego_pose: Pose,
    /// The generated latent `[tokens, channels]`.
    pub latent: Tensor,
}

impl PredictedFrame {
    pub fn new(g: &FrameGeometry, png: &[u8], ego_pose: Pose, latent: Tensor) -> Self {
        let (h, w) = (g.height, g.width);
        Self {
            depth: Tensor::new(&[h, w], &g.depth),
            depth_conf: Tensor::new(&[h, w], &g.depth_conf),
            points: Tensor::new(&[h, w, 3], &g.points),
            points_conf: Tensor::new(&[h, w], &g.points_conf),
            png_b64: BASE64.encode(png),
            ego_pose,
            latent,
        }
    }
}

/// `POST /v1/predict?format=json`.
#[derive(Serialize, ToSchema)]
pub struct PredictReply {
    pub frames: Vec<PredictedFrame>,
    pub trajectory: Plan,
    pub model: Model,
}

/// Every error: one line naming the thing and the problem, the request field at fault, and the
/// request id to quote.
#[derive(Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: String,
    pub field: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
}

/// `POST /v1/sessions`: 201.
#[derive(Serialize, ToSchema)]
pub struct SessionCreated {
    /// Opaque; used in the session's paths.
    pub session_id: String,
    /// Frames the session's window holds.
    pub window: usize,
    pub expires_in_s: f64,
}

/// `POST /v1/sessions/{id}/frames`.
#[derive(Serialize, ToSchema)]
pub struct SessionPushReply {
    pub trajectory: Plan,
    pub frames_in_window: usize,
    pub model: Model,
    /// With `include=depth`: the newest frame's `[1, H, W]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth: Option<Tensor>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_conf: Option<Tensor>,
    /// With `include=points`: the newest frame's `[1, H, W, 3]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub points: Option<Tensor>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub points_conf: Option<Tensor>,
}

#[derive(Serialize, ToSchema)]
pub struct FrameSize {
    pub width: u32,
    pub height: u32,
}

/// `GET /v1/sessions/{id}`.
#[derive(Serialize, ToSchema)]
pub struct SessionState {
    pub frames_in_window: usize,
    pub expires_in_s: f64,
    /// The size every frame of the session has; null before the first push.
    pub frame_size: Option<FrameSize>,
}

/// A task request as `multipart/form-data`.
#[derive(ToSchema)]
#[allow(dead_code)] // documents the body; the handlers read it part by part
pub struct TaskForm {
    /// PNG or JPEG files, oldest first (1 to the model's history frames).
    #[schema(value_type = Vec<String>, format = Binary)]
    frame: Vec<Vec<u8>>,
    /// `{"velocity":[vx,vy],"acceleration":[ax,ay]}` for every frame, or a list with one per frame.
    ego: Option<String>,
    /// `left`, `straight`, `right` or `unknown` (default).
    command: Option<String>,
}

/// A task request as JSON.
#[derive(ToSchema)]
#[allow(dead_code)] // documents the body; the handlers read it key by key
pub struct TaskJson {
    /// Base64 PNG or JPEG files, oldest first.
    frames: Vec<String>,
    /// One ego status object for every frame, or a list with one per frame; null means none.
    #[schema(value_type = Option<Object>)]
    ego: Option<serde_json::Value>,
    command: Option<String>,
}

/// A session push as JSON (multipart takes one `frame` part and the same `ego` / `command`).
#[derive(ToSchema)]
#[allow(dead_code)] // documents the body; the handler reads it key by key
pub struct PushJson {
    /// One base64 PNG or JPEG.
    frame: String,
    /// One ego status object.
    #[schema(value_type = Option<Object>)]
    ego: Option<serde_json::Value>,
    command: Option<String>,
}

/// `POST /v1/sessions` body (optional).
#[derive(ToSchema)]
#[allow(dead_code)] // documents the body; the handler reads it key by key
pub struct SessionOptions {
    /// The session's command until a push names another.
    command: Option<String>,
    /// Idle seconds before eviction (default `--session-ttl-s`, at most 3600).
    ttl_s: Option<f64>,
}

/// Query of `POST /v1/plan`.
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // documents the query; the handler checks it against the contract
pub struct PlanQuery {
    /// Euler steps of the trajectory DiT (1 to 200; the model's default when absent).
    steps: Option<u32>,
    /// Diffusion noise seed.
    seed: Option<u64>,
}

/// Query of `POST /v1/reconstruct`.
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // documents the query
pub struct ReconstructQuery {
    /// `json` (default), `npz` or `ply`.
    format: Option<String>,
    /// PLY: drop points below this confidence.
    min_conf: Option<f32>,
}

/// Query of `POST /v1/predict`.
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // documents the query
pub struct PredictQuery {
    /// `json` (default) or `png` (the first predicted frame).
    format: Option<String>,
    /// Future frames (1 to 16).
    horizon: Option<u32>,
    /// Euler steps of the frame DiT (1 to 200).
    steps: Option<u32>,
    seed: Option<u64>,
    /// `reprojected` (default: the newest frame carried to each predicted frame's pose
    /// through its predicted depth, the decoded frame where the camera did not see) or
    /// `decoded` (the RGB decoder's frame alone).
    render: Option<String>,
}

/// Query of `POST /v1/sessions/{id}/frames`.
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // documents the query
pub struct PushQuery {
    steps: Option<u32>,
    seed: Option<u64>,
    /// `depth` or `points`: the newest frame's reconstruction.
    include: Option<String>,
}

/// An Open Inference Protocol document (request, response or metadata), as the protocol
/// defines it.
#[derive(ToSchema)]
#[schema(value_type = Object)]
#[allow(dead_code)] // documents the protocol's JSON; the handlers build it as values
pub struct OipJson(serde_json::Value);

/// A probe's answer: `{"ready": bool}` or `{"live": bool}`.
#[derive(ToSchema)]
#[allow(dead_code)] // documents the probes
pub struct ProbeJson {
    ready: Option<bool>,
    live: Option<bool>,
}

/// The answer of a route whose path names something that does not exist.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documents the status `error.rs` maps to
pub enum NotFound {
    /// No such model (or version), or no such session (never opened, closed, or expired).
    #[response(status = 404)]
    NotFound(ErrorBody),
}

/// The errors every task endpoint may answer.
#[derive(utoipa::IntoResponses)]
#[allow(dead_code)] // documents the statuses `error.rs` maps to
pub enum TaskErrors {
    /// Unreadable request: image, JSON, multipart, base64, command, format, query.
    #[response(status = 400)]
    BadRequest(ErrorBody),
    /// A missing or wrong API key (`--api-key`).
    #[response(status = 401)]
    Unauthorized(ErrorBody),
    /// Body over `--body-limit-mb`.
    #[response(status = 413)]
    TooLarge(ErrorBody),
    /// A request the model cannot take: frame count, sizes, ego values, ranges, limits.
    #[response(status = 422)]
    Unprocessable(ErrorBody),
    /// The engine queue (or the session limit) is full.
    #[response(status = 429)]
    Busy(ErrorBody),
    /// A fault of the server's; the detail is in its log under the request id.
    #[response(status = 500)]
    Internal(ErrorBody),
    /// Loading, or shutting down.
    #[response(status = 503)]
    Unavailable(ErrorBody),
    /// Not answered within `--request-timeout-s`.
    #[response(status = 504)]
    Timeout(ErrorBody),
}
