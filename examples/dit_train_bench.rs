//! Times one training step of the frame DiT and of the trajectory DiT at stage 2's shapes (the
//! `sim` preset, batches of 64, 29 tokens per frame), on random weights: the forward pass, the
//! backward pass and the optimiser's update (AdamW as stage 2 runs it), and prints one JSON line
//! per model with the medians. `tools/bench_dit_train.py`
//! runs it beside the same work in PyTorch.
//!
//!   cargo run --release --example dit_train_bench -- [REPS [frame_dit|trajectory_dit]]
use std::time::Instant;

use candle_core::{Device, Tensor};
use unidwm::models::frame_dit::FrameDit;
use unidwm::models::trajectory_dit::TrajectoryDit;
use unidwm::models::world_model::{preset_static_encoder, WorldModelConfig};
use unidwm::train::params::{AdamW, AdamWConfig, Params};

const BATCH: usize = 64;
const TOKENS: usize = 29;

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Prints the median forward, backward and update seconds of `loss` over `reps` steps after
/// one warm-up, each step updating `params` with AdamW.
fn time(
    model: &str,
    reps: usize,
    params: &Params,
    loss: impl Fn() -> unidwm::Result<Tensor>,
) -> unidwm::Result<()> {
    let mut opt = AdamW::new(AdamWConfig::default(), &[(model, params)])?;
    let (mut forward, mut backward, mut update) = (Vec::new(), Vec::new(), Vec::new());
    for rep in 0..=reps {
        let t0 = Instant::now();
        let l = loss()?;
        let t1 = Instant::now();
        let grads = l.backward()?;
        let t2 = Instant::now();
        opt.step(&grads, 1e-4)?;
        if rep > 0 {
            forward.push((t1 - t0).as_secs_f64());
            backward.push((t2 - t1).as_secs_f64());
            update.push(t2.elapsed().as_secs_f64());
        }
    }
    let (f, b, u) = (median(forward), median(backward), median(update));
    println!(r#"{{"model":"{model}","forward_s":{f:.4},"backward_s":{b:.4},"update_s":{u:.4}}}"#);
    Ok(())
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
    let cfg = WorldModelConfig::preset(
        "sim",
        &encoder,
        "static_encoder",
        Some(unidwm::sim::FRONT_CAMERA),
    )?;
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
        let params = Params::init(0, &dev, |vb| FrameDit::new(&cfg.frame_dit, vb))?;
        let frame_dit = FrameDit::new(&cfg.frame_dit, params.var_builder())?;
        let (history, x, target) = (
            randn(&[BATCH, n, TOKENS, c])?,
            randn(&[BATCH, 1, TOKENS, c])?,
            randn(&[BATCH, 1, TOKENS, c])?,
        );
        time("frame_dit", reps, &params, || {
            let v = frame_dit.velocity_joint(&history, &x, &taus, &command)?;
            Ok((v - &target)?.sqr()?.mean_all()?)
        })?;
    }
    if !runs("trajectory_dit") {
        return Ok(());
    }

    let params = Params::init(0, &dev, |vb| TrajectoryDit::new(&cfg.trajectory_dit, vb))?;
    let traj_dit = TrajectoryDit::new(&cfg.trajectory_dit, params.var_builder())?;
    let poses = cfg.trajectory_dit.poses;
    let (frame, ego, x, target) = (
        randn(&[BATCH, TOKENS, c])?,
        randn(&[BATCH, n, 8])?,
        randn(&[BATCH, poses, 3])?,
        randn(&[BATCH, poses, 3])?,
    );
    time("trajectory_dit", reps, &params, || {
        let ctx = traj_dit.context(&frame, &ego)?;
        let v = traj_dit.velocity(&x, &taus, &command, &ctx)?;
        Ok((v - &target)?.sqr()?.mean_all()?)
    })
}
