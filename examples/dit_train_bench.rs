//! Times one training step's forward and backward pass of the frame DiT and of the trajectory
//! DiT at stage 2's shapes (the `sim` preset, batches of 64, 29 tokens per frame), on random
//! weights, and prints one JSON line per model with the medians. `tools/bench_dit_train.py`
//! runs it beside the same work in PyTorch.
//!
//!   cargo run --release --example dit_train_bench -- [REPS [frame_dit|trajectory_dit]]
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unidwm::models::frame_dit::FrameDit;
use unidwm::models::trajectory_dit::TrajectoryDit;
use unidwm::models::world_model::{preset_static_encoder, WorldModelConfig};

const BATCH: usize = 64;
const TOKENS: usize = 29;

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Forward and backward seconds of `loss` over `reps` runs after one warm-up.
fn time(reps: usize, loss: impl Fn() -> unidwm::Result<Tensor>) -> unidwm::Result<(f64, f64)> {
    let (mut forward, mut backward) = (Vec::new(), Vec::new());
    for rep in 0..=reps {
        let t0 = Instant::now();
        let l = loss()?;
        let t1 = Instant::now();
        l.backward()?;
        if rep > 0 {
            forward.push((t1 - t0).as_secs_f64());
            backward.push(t1.elapsed().as_secs_f64());
        }
    }
    Ok((median(forward), median(backward)))
}

fn main() -> unidwm::Result<()> {
    unidwm::memory::keep_freed_memory();
    let dev = Device::Cpu;
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let only = std::env::args().nth(2);
    let runs = |model: &str| only.as_deref().is_none_or(|o| o == model);
    let encoder = preset_static_encoder("sim")?;
    let cfg = WorldModelConfig::preset("sim", &encoder, "static_encoder")?;
    let c = cfg.frame_dit.latent_dim;
    let n = cfg.history_frames;
    let randn = |dims: &[usize]| Tensor::randn(0f32, 1., dims, &dev);
    let command: Vec<f32> = (0..BATCH * 4)
        .map(|i| f32::from(i % 4 == (i / 4) % 4))
        .collect();
    let command = Tensor::from_vec(command, (BATCH, 4), &dev)?;
    let taus: Vec<f32> = (0..BATCH)
        .map(|i| (i as f32 + 0.5) / BATCH as f32)
        .collect();

    if runs("frame_dit") {
        let frame_vars = VarMap::new();
        let frame_dit = FrameDit::new(
            &cfg.frame_dit,
            VarBuilder::from_varmap(&frame_vars, DType::F32, &dev),
        )?;
        let (history, x, target) = (
            randn(&[BATCH, n, TOKENS, c])?,
            randn(&[BATCH, 1, TOKENS, c])?,
            randn(&[BATCH, 1, TOKENS, c])?,
        );
        let (fwd, bwd) = time(reps, || {
            let v = frame_dit.velocity_joint(&history, &x, &taus, &command)?;
            Ok((v - &target)?.sqr()?.mean_all()?)
        })?;
        println!(r#"{{"model":"frame_dit","forward_s":{fwd:.4},"backward_s":{bwd:.4}}}"#);
    }
    if !runs("trajectory_dit") {
        return Ok(());
    }

    let traj_vars = VarMap::new();
    let traj_dit = TrajectoryDit::new(
        &cfg.trajectory_dit,
        VarBuilder::from_varmap(&traj_vars, DType::F32, &dev),
    )?;
    let poses = cfg.trajectory_dit.poses;
    let (frame, ego, x, target) = (
        randn(&[BATCH, TOKENS, c])?,
        randn(&[BATCH, n, 8])?,
        randn(&[BATCH, poses, 3])?,
        randn(&[BATCH, poses, 3])?,
    );
    let (fwd, bwd) = time(reps, || {
        let ctx = traj_dit.context(&frame, &ego)?;
        let v = traj_dit.velocity(&x, &taus, &command, &ctx)?;
        Ok((v - &target)?.sqr()?.mean_all()?)
    })?;
    println!(r#"{{"model":"trajectory_dit","forward_s":{fwd:.4},"backward_s":{bwd:.4}}}"#);
    Ok(())
}
