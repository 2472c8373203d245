//! Times the operations of one trajectory-DiT block of the paper preset (344 tokens: 336 latent
//! tokens and 8 poses, width 336, 8 heads of 42, MLP 1344), batch 1, to see where a plan's five
//! trajectory steps go. `cargo run --release --example dit_ops_bench [-- bf16]` (a
//! `--precision` value: f32, the default, bf16 or auto).
mod ops_timing;

use candle_core::{Device, Module, Tensor};
use unidwm::models::layers::Linear;
use unidwm::ops;

use ops_timing::{compute_from_args, time};

fn main() -> candle_core::Result<()> {
    let compute = compute_from_args();
    let dev = Device::Cpu;
    let (t, d, hidden, heads) = (344usize, 336usize, 1344usize, 8usize);
    let rows = t as f64;
    let linear = |i: usize, o: usize| -> candle_core::Result<Linear> {
        let w = Tensor::randn(0f32, 0.02, (o, i), &dev)?;
        let b = Tensor::randn(0f32, 0.02, o, &dev)?;
        Ok(Linear::from_weights(w, Some(b), compute))
    };
    let (modulation, qkv, proj) = (linear(d, 6 * d)?, linear(d, 3 * d)?, linear(d, d)?);
    let (fc1, fc2) = (linear(d, hidden)?, linear(hidden, d)?);
    let x = Tensor::randn(0f32, 1.0, (1, t, d), &dev)?;
    let cond = Tensor::randn(0f32, 1.0, (1, 1, d), &dev)?;
    let m = modulation.forward(&cond)?;
    let (shift, scale) = (m.narrow(2, 0, d)?, m.narrow(2, d, d)?);
    let gate = m.narrow(2, 2 * d, d)?;
    let qkv_out = qkv.forward(&x)?;
    let h = fc1.forward(&x)?;
    let gemm = |k: usize, n: usize| 2.0 * rows * (k * n) as f64;
    time("modulation (1 row)", 2.0 * (d * 6 * d) as f64, || {
        modulation.forward(&cond)
    });
    time("modulated norm", 0.0, || {
        ops::fused::norm_affine(&x, &shift, &scale, 1e-6, true)
    });
    time("qkv linear", gemm(d, 3 * d), || qkv.forward(&x));
    let attn_flops = 4.0 * (heads * t * t * (d / heads)) as f64;
    time("packed attention", attn_flops, || {
        ops::packed_attention(&qkv_out, heads, false, compute)
    });
    time("proj linear", gemm(d, d), || proj.forward(&x));
    time("gated residual", 0.0, || {
        ops::fused::gated_residual(&x, &x, &gate)
    });
    time("fc1 linear", gemm(d, hidden), || fc1.forward(&x));
    time("gelu (tanh)", 0.0, || ops::Unary::GeluTanh.forward(&h));
    time("fc2 linear", gemm(hidden, d), || fc2.forward(&h));
    Ok(())
}
