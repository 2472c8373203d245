//! One trajectory-DiT step of the paper preset (16 blocks of width 336 over 336 latent tokens
//! and 8 poses, batch 1), f32 against a second precision, the two taking turns in one process.
//! Between two `bench-world` runs minutes apart the host's load drifts enough to swing this
//! 0.1 s stage's ratio from 0.6x to 1.0x; here each pair of calls is a few milliseconds apart.
//! Prints the medians and the median of the pairs' ratios.
//!
//! `cargo run --release --example trajectory_step_bench [-- bf16|auto] [PAIRS]`
// Only its precision argument: this bench times whole steps, not operations.
#[allow(dead_code)]
mod ops_timing;

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unidwm::models::trajectory_dit::{TrajectoryDit, TrajectoryDitConfig};
use unidwm::models::vars::Vars;
use unidwm::models::world_model::{preset_static_encoder, WorldModelConfig};
use unidwm::precision::Compute;

use ops_timing::compute_from_args;

/// The trajectory DiT at `compute` with random weights (normal, std 0.02), as plain tensors:
/// the variables of a `VarMap` are tracked for gradients, and tracked weights take the training
/// kernels (f32 attention), which is not what a server runs.
fn random_dit(cfg: &TrajectoryDitConfig, compute: Compute) -> candle_core::Result<TrajectoryDit> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    // Built once only to learn the parameters' names and shapes.
    TrajectoryDit::new(cfg, Vars::new(vb, Compute::F32)).map_err(candle_core::Error::wrap)?;
    let weights = varmap
        .data()
        .lock()
        .expect("the var map")
        .iter()
        .map(|(name, var)| {
            Ok((
                name.clone(),
                Tensor::randn(0f32, 0.02, var.shape(), &Device::Cpu)?,
            ))
        })
        .collect::<candle_core::Result<HashMap<_, _>>>()?;
    let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
    TrajectoryDit::new(cfg, Vars::new(vb, compute)).map_err(candle_core::Error::wrap)
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() -> candle_core::Result<()> {
    // As the world model builds it: what int8 leaves unquantised.
    let compute = compute_from_args().unquantized();
    let pairs: usize = std::env::args()
        .nth(2)
        .map_or(30, |p| p.parse().expect("PAIRS: a count"));
    let preset = "unidwm-dinov3-b";
    let arch = preset_static_encoder(preset).map_err(candle_core::Error::wrap)?;
    let cfg = WorldModelConfig::preset(preset, &arch, "static_encoder", None)
        .map_err(candle_core::Error::wrap)?
        .trajectory_dit;
    let dev = Device::Cpu;
    let tokens = 14 * 24;
    let frame = Tensor::randn(0f32, 1.0, (1, tokens, cfg.latent_dim), &dev)?;
    let ego = Tensor::randn(0f32, 1.0, (1, cfg.ego_history, 4), &dev)?;
    let command = Tensor::new(&[[0f32, 1.0, 0.0, 0.0]], &dev)?;
    let pose = Tensor::randn(0f32, 1.0, (1, cfg.poses, 3), &dev)?;
    let models = [random_dit(&cfg, Compute::F32)?, random_dit(&cfg, compute)?];
    let contexts = models
        .iter()
        .map(|m| m.context(&frame, &ego))
        .collect::<Result<Vec<_>, _>>()
        .map_err(candle_core::Error::wrap)?;
    let step = |i: usize| -> candle_core::Result<f64> {
        let start = Instant::now();
        let v = models[i]
            .velocity(&pose, &[0.5], &command, &contexts[i])
            .map_err(candle_core::Error::wrap)?;
        std::hint::black_box(v);
        Ok(start.elapsed().as_secs_f64())
    };
    step(0)?;
    step(1)?;
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..pairs {
        for (i, t) in times.iter_mut().enumerate() {
            t.push(step(i)?);
        }
    }
    let ratios: Vec<f64> = times[1].iter().zip(&times[0]).map(|(b, a)| b / a).collect();
    println!(
        "trajectory DiT step, {pairs} pairs: f32 {:.4} s, {compute} {:.4} s, ratio {:.2}x \
         (median of the pairs' ratios)",
        median(times[0].clone()),
        median(times[1].clone()),
        median(ratios)
    );
    Ok(())
}
