//! What the served model is: its name, preset, input size, precision and default step
//! counts, as the engine's admission, the metrics and every transport's metadata read it.

use crate::pipeline::Pipeline;
use crate::request::ModelLimits;

/// The name the model is served under (OIP `/v2/models/{name}`).
pub const MODEL_NAME: &str = "unidwm";

/// What the served model is.
#[derive(Clone, Debug)]
pub struct ModelInfo {
    pub name: String,
    pub preset: String,
    pub trained: bool,
    /// `embedded` or the model directory.
    pub source: String,
    pub height: usize,
    pub width: usize,
    pub history_frames: usize,
    pub poses: usize,
    pub interval_s: f32,
    /// GEMM precision: `f32` or `bf16` (see `unidwm_kernels::bf16`), and its kernel.
    pub precision: String,
    pub kernel: String,
    /// Default Euler steps of the trajectory and frame DiTs (what a request without `steps`
    /// costs).
    pub trajectory_steps: usize,
    pub frame_steps: usize,
}

impl ModelInfo {
    /// The info of a loaded pipeline; `source` is `embedded` or the model directory.
    pub fn of(pipeline: &Pipeline, preset: &str, source: &str) -> Self {
        let cfg = pipeline.config();
        Self {
            name: MODEL_NAME.to_string(),
            preset: preset.to_string(),
            trained: cfg.trained,
            source: source.to_string(),
            height: cfg.input.height,
            width: cfg.input.width,
            history_frames: cfg.history_frames,
            poses: cfg.trajectory_dit.poses,
            interval_s: cfg.trajectory.interval_s,
            precision: pipeline.model().compute.precision_name().to_string(),
            kernel: pipeline.model().compute.kernel_name().to_string(),
            trajectory_steps: cfg.sampling.trajectory_steps,
            frame_steps: cfg.sampling.frame_steps,
        }
    }

    /// What the request contract checks requests against, with the default pixel limit.
    pub fn limits(&self) -> ModelLimits {
        ModelLimits::new(self.history_frames, (self.height, self.width))
    }
}
