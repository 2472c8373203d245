//! What the served model is: its name, preset, input size, precision and default step
//! counts, as the engine's admission, the metrics and every transport's metadata read it.

use serde_json::{json, Value};
use unidwm_kernels::selection::KernelChoice;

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
    /// How the kernel was chosen ([`kernel_report`]); null when not known.
    pub kernels: Value,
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
            kernels: Value::Null,
            trajectory_steps: cfg.sampling.trajectory_steps,
            frame_steps: cfg.sampling.frame_steps,
        }
    }

    /// What the request contract checks requests against, with the default pixel limit.
    pub fn limits(&self) -> ModelLimits {
        ModelLimits::new(self.history_frames, (self.height, self.width))
    }
}

/// The kernel choice as `unidwm info` and the model metadata report it: the CPU and the
/// instruction sets used, each timed candidate's GFLOP/s, what runs, and the self-check.
pub fn kernel_report(choice: &KernelChoice) -> Value {
    let candidates: Vec<Value> = choice
        .candidates
        .iter()
        .map(|c| json!({"kernel": c.compute.kernel_name(), "gflops": rounded(c.gflops, 2)}))
        .collect();
    json!({
        "cpu": {
            "model": choice.cpu.model,
            "signature": choice.cpu.signature,
            "features": choice.cpu.features,
        },
        "requested": choice.requested.name(),
        "precision": choice.compute.precision_name(),
        "kernel": choice.compute.kernel_name(),
        // What int8 leaves unquantised (convolutions, attention's products, the planner's
        // head) runs on: f32 or a bf16 kernel; the same as `kernel` for f32 and bf16.
        "unquantized_kernel": choice.compute.unquantized().kernel_name(),
        "candidates": candidates,
        // A file: the candidates were timed by an earlier process on this machine and read
        // from it; null: timed by this one (or not timed, for an explicit precision).
        "timings_from": choice.timings_from,
        "self_check": {
            "kernel": choice.self_check.compute.kernel_name(),
            "passed": choice.self_check.passed,
            "worst_fraction_of_bound": rounded(choice.self_check.worst_fraction_of_bound, 4),
        },
        "fallback": choice.fallback,
    })
}

/// `x` to `decimals` places, for a report read by people (and a finite number for JSON).
fn rounded(x: f64, decimals: i32) -> f64 {
    let scale = 10f64.powi(decimals);
    if x.is_finite() {
        (x * scale).round() / scale
    } else {
        f64::MAX
    }
}
