//! How far the ego decoder's poses are off on true frames, to tell its own error from the frame
//! DiT's in `next_frame.ego_pose_error_m`: on 200 validation sequences, the embedded default's
//! mean `(x, y)` error of the history poses, of the last history step (frame n-2 to n-1, in
//! its history window) and of the true next frame (encoded with its ego status, decoded in the
//! window predict uses, `src/pipeline.rs` `generated_ego_poses`).
//!
//! `cargo run --release --example ego_pose_probe [MODEL_DIR]` (default: the embedded model)
use candle_core::{Device, Tensor};
use unidwm::domain::{compose_poses, invert_pose, Pose};
use unidwm::embedded::load_model;
use unidwm::eval::metrics::PoseErrorAccumulator;
use unidwm::pipeline::Pipeline;
use unidwm::sim::VALIDATION_SEEDS;

fn main() -> unidwm::Result<()> {
    let model_dir = std::env::args().nth(1).map(std::path::PathBuf::from);
    let p = Pipeline::new(load_model(
        model_dir.as_deref(),
        &Device::Cpu,
        unidwm::precision::Compute::F32,
    )?);
    let (h, w) = (p.config().input.height, p.config().input.width);
    let mut history = PoseErrorAccumulator::default();
    let mut last_step = PoseErrorAccumulator::default();
    let mut next = PoseErrorAccumulator::default();
    // The motion from the window's second-last frame to its last, as predict reads it.
    let step = |d: &[Pose]| compose_poses(invert_pose(d[d.len() - 2]), d[d.len() - 1]);
    for seed in VALIDATION_SEEDS.start..VALIDATION_SEEDS.start + 200 {
        let s = unidwm::sim::sample(seed, h, w)?;
        let frames = s.images.len(); // history + next
        let n = frames - 1;
        let ego = Tensor::from_vec(s.ego.clone(), (1, frames, 8), &Device::Cpu)?;
        let z = p.dynamic(&p.static_tokens(&p.model_frames(&s.images))?, &ego)?;
        let truth: Vec<Pose> = s
            .history_poses
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect();
        let decoded = p.ego_poses(&z.narrow(1, 0, n)?)?;
        for (d, t) in decoded.iter().zip(&truth) {
            history.add(*d, *t);
        }
        last_step.add(step(&decoded), step(&truth));
        let window = p.ego_poses(&z.narrow(1, 1, n)?)?;
        next.add(step(&window), [s.future[0], s.future[1], s.future[2]]);
    }
    println!(
        "mean (x, y) error, m: history poses {:.3}; last history step {:.3}; true next frame {:.3}",
        history.mean(),
        last_step.mean(),
        next.mean()
    );
    Ok(())
}
