//! One trajectory-DiT step of the paper preset (16 blocks of width 336 over 336 latent tokens
//! and 8 poses, batch 1), f32 against a second precision, the two taking turns in one process.
//! Between two `bench-world` runs minutes apart the host's load drifts enough to swing this
//! 0.1 s stage's ratio from 0.6x to 1.0x; here each pair of calls is a few milliseconds apart.
//! Prints the medians and the median of the pairs' ratios.
//!
//! `cargo run --release --example trajectory_step_bench [-- bf16|auto] [PAIRS]`
mod ops_timing;

use candle_core::{Device, Tensor};
use unidwm::models::trajectory_dit::TrajectoryDit;
use unidwm::precision::Compute;

use ops_timing::{compute_from_args, paired, pairs_from_args, paper_preset, random_network};

fn main() -> candle_core::Result<()> {
    // As the world model builds it: what int8 leaves unquantised.
    let compute = compute_from_args().unquantized();
    let pairs = pairs_from_args(30);
    let cfg = paper_preset()?.trajectory_dit;
    let dev = Device::Cpu;
    let tokens = 14 * 24;
    let frame = Tensor::randn(0f32, 1.0, (1, tokens, cfg.latent_dim), &dev)?;
    let ego = Tensor::randn(0f32, 1.0, (1, cfg.ego_history, 4), &dev)?;
    let command = Tensor::new(&[[0f32, 1.0, 0.0, 0.0]], &dev)?;
    let pose = Tensor::randn(0f32, 1.0, (1, cfg.poses, 3), &dev)?;
    let dit = |compute| random_network(|vb| TrajectoryDit::new(&cfg, vb), compute);
    let models = [dit(Compute::F32)?, dit(compute)?];
    let contexts = models
        .iter()
        .map(|m| m.context(&frame, &ego))
        .collect::<Result<Vec<_>, _>>()
        .map_err(candle_core::Error::wrap)?;
    paired("trajectory DiT step", pairs, compute, |i| {
        let v = models[i]
            .velocity(&pose, &[0.5], &command, &contexts[i])
            .map_err(candle_core::Error::wrap)?;
        std::hint::black_box(v);
        Ok(())
    })
}
