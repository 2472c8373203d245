//! The 3x3 convolutions of the paper preset's geometry decoder (DPT fusion at 256 channels,
//! its output convolutions, and the stride-2 one that halves its coarsest level), batch 4,
//! channel-last, at the precision of the first argument: f32 runs the stride-1 ones as
//! Winograd F(2x2, 3x3), bf16 as three kernel-row GEMMs; the strided one is one GEMM over
//! im2col patches under both.
//!
//! `cargo run --release --example conv3x3_bench [-- bf16]`
mod ops_timing;

use candle_core::{Device, Tensor};
use unidwm::conv::Conv2d;

use ops_timing::{compute_from_args, time};

fn main() -> candle_core::Result<()> {
    let compute = compute_from_args();
    let dev = Device::Cpu;
    for (h, w, ci, co, stride) in [
        (28, 48, 256, 256, 1),
        (56, 96, 256, 256, 1),
        (112, 192, 256, 128, 1),
        (224, 384, 128, 64, 1),
        (14, 24, 1024, 1024, 2),
    ] {
        let weight = Tensor::randn(0f32, 0.02, (co, ci, 3, 3), &dev)?;
        let conv = Conv2d::from_torch(&weight, None, stride, compute)?;
        let x = Tensor::randn(0f32, 1.0, (4, h, w, ci), &dev)?;
        let outputs = 4 * h.div_ceil(stride) * w.div_ceil(stride);
        let flops = 2.0 * (outputs * 9 * ci * co) as f64;
        let label = format!("{h}x{w} {ci}->{co} stride {stride}");
        time(&label, flops, || conv.forward(&x));
    }
    Ok(())
}
