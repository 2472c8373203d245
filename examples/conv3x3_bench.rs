//! The 3x3 convolutions of the paper preset's geometry decoder (DPT fusion at 256 channels,
//! its output convolutions), batch 4, channel-last, at the precision of the first argument:
//! f32 runs them as Winograd F(2x2, 3x3), bf16 as three kernel-row GEMMs.
//!
//! `cargo run --release --example conv3x3_bench [-- bf16]`
mod ops_timing;

use candle_core::{Device, Tensor};
use unidwm::conv::Conv2d;

use ops_timing::{compute_from_args, time};

fn main() -> candle_core::Result<()> {
    let compute = compute_from_args();
    let dev = Device::Cpu;
    for (h, w, ci, co) in [
        (28, 48, 256, 256),
        (56, 96, 256, 256),
        (112, 192, 256, 128),
        (224, 384, 128, 64),
    ] {
        let weight = Tensor::randn(0f32, 0.02, (co, ci, 3, 3), &dev)?;
        let conv = Conv2d::from_torch(&weight, None, 1, compute)?;
        let x = Tensor::randn(0f32, 1.0, (4, h, w, ci), &dev)?;
        let flops = 2.0 * (4 * h * w * 9 * ci * co) as f64;
        time(&format!("{h}x{w} {ci}->{co}"), flops, || conv.forward(&x));
    }
    Ok(())
}
