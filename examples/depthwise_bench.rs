//! Depthwise 3x3 convolution on a GLUMBConv-sized input (DC-AE f32c32 encoder stage 3 at
//! 224x384, batch 4: 512 channels expanded to 2 x 2048), unidwm's kernel against Candle's
//! grouped `conv2d` (one convolution per channel).
//!
//!   cargo run --release --example depthwise_bench

use std::time::Instant;

use candle_core::{Device, Tensor};
use unidwm::conv::DepthwiseConv2d;

fn median(mut f: impl FnMut(), iters: usize) -> f64 {
    f();
    let mut times: Vec<f64> = (0..iters)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn main() -> candle_core::Result<()> {
    let (n, c, h, w) = (4, 4096, 28, 48);
    let dev = Device::Cpu;
    let x_nchw = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev)?;
    let x_nhwc = x_nchw.permute((0, 2, 3, 1))?.contiguous()?;
    let weight = Tensor::randn(0f32, 1.0, (c, 1, 3, 3), &dev)?;
    let bias = Tensor::randn(0f32, 1.0, c, &dev)?;
    let conv = DepthwiseConv2d::from_torch(&weight, Some(&bias))?;

    let ours = median(|| drop(conv.forward(&x_nhwc).unwrap()), 10);
    let candle = median(
        || {
            let y = x_nchw.conv2d(&weight, 1, 1, 1, c).unwrap();
            drop(
                y.broadcast_add(&bias.reshape((1, c, 1, 1)).unwrap())
                    .unwrap(),
            );
        },
        3,
    );
    let a = conv.forward(&x_nhwc)?;
    let b = x_nchw
        .conv2d(&weight, 1, 1, 1, c)?
        .broadcast_add(&bias.reshape((1, c, 1, 1))?)?
        .permute((0, 2, 3, 1))?;
    let err = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    println!(
        "depthwise 3x3 on {n}x{c}x{h}x{w} (+bias), {} threads: unidwm {:.2} ms, Candle grouped \
         conv2d {:.1} ms, {:.0}x faster (max abs diff {err:.1e})",
        rayon::current_num_threads(),
        ours * 1e3,
        candle * 1e3,
        candle / ours
    );
    Ok(())
}
