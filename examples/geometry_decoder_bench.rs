//! The paper preset's geometry decoder (four blocks over each frame's 337 tokens, then the DPT
//! fusion of 256-channel 3x3 convolutions up to 224 x 384) on 4 frames, f32 against a second
//! precision, the two taking turns in one process (as `trajectory_step_bench`, and for the
//! same reason: the host's load drifts between `bench-world` runs minutes apart).
//!
//! `cargo run --release --example geometry_decoder_bench [-- bf16|auto] [PAIRS]`
mod ops_timing;

use candle_core::{Device, Tensor};
use unidwm::models::geometry_decoder::GeometryDecoder;
use unidwm::precision::Compute;

use ops_timing::{compute_from_args, paired, pairs_from_args, paper_preset, random_network};

fn main() -> candle_core::Result<()> {
    let compute = compute_from_args();
    let pairs = pairs_from_args(5);
    let cfg = paper_preset()?;
    let (grid, size) = (cfg.grid(), (cfg.input.height, cfg.input.width));
    let decoder = |compute| {
        random_network(
            |vb| GeometryDecoder::new(&cfg.geometry_decoder, vb),
            compute,
        )
    };
    let models = [decoder(Compute::F32)?, decoder(compute)?];
    let tokens = grid.0 * grid.1 + 1;
    let z = Tensor::randn(
        0f32,
        1.0,
        (
            1,
            cfg.history_frames,
            tokens,
            cfg.geometry_decoder.latent_dim,
        ),
        &Device::Cpu,
    )?;
    paired("geometry decoder", pairs, compute, |i| {
        let g = models[i]
            .forward(&z, grid, size)
            .map_err(candle_core::Error::wrap)?;
        std::hint::black_box(g);
        Ok(())
    })
}
