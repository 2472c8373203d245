//! Times the operations of one DINOv3 ViT-B/16 layer at batch 4 x 224x384 (1364 tokens), to see
//! where the encoder's time goes. `cargo run --release --example dinov3_ops_bench [-- bf16]`
//! (the argument is a `--precision` value: f32, the default, bf16 or auto; a second argument
//! keeps only the operations whose label contains it).
mod ops_timing;

use candle_core::{Device, Tensor};
use unidwm::models::layers::Linear;
use unidwm::ops;

use ops_timing::{compute_from_args, time};

fn main() -> candle_core::Result<()> {
    let compute = compute_from_args();
    let dev = Device::Cpu;
    let (b, t, d, i, h) = (4usize, 341usize, 768usize, 3072usize, 12usize);
    let rows = (b * t) as f64;
    let x = Tensor::randn(0f32, 1.0, (b, t, d), &dev)?;
    let wqkv = Tensor::randn(0f32, 0.02, (3 * d, d), &dev)?;
    let bqkv = Tensor::randn(0f32, 0.02, 3 * d, &dev)?;
    let wo = Tensor::randn(0f32, 0.02, (d, d), &dev)?;
    let bo = Tensor::randn(0f32, 0.02, d, &dev)?;
    let wup = Tensor::randn(0f32, 0.02, (i, d), &dev)?;
    let bup = Tensor::randn(0f32, 0.02, i, &dev)?;
    let wdown = Tensor::randn(0f32, 0.02, (d, i), &dev)?;
    let ln_w = Tensor::ones(d, candle_core::DType::F32, &dev)?;
    let ln_b = Tensor::zeros(d, candle_core::DType::F32, &dev)?;
    // Layers, so that bf16 weights are packed once (as the model runs them).
    let qkv_l = Linear::from_weights(wqkv.clone(), Some(bqkv.clone()), compute);
    let o_l = Linear::from_weights(wo.clone(), Some(bo.clone()), compute);
    let up_l = Linear::from_weights(wup.clone(), Some(bup.clone()), compute);
    let down_l = Linear::from_weights(wdown.clone(), None, compute);
    use candle_core::Module;
    let qkv = qkv_l.forward(&x)?;
    let cos = Tensor::randn(0f32, 1.0, (t - 5, d / h), &dev)?;
    let sin = Tensor::randn(0f32, 1.0, (t - 5, d / h), &dev)?;
    let up = up_l.forward(&x)?;
    let attn_flops = (b * h) as f64 * 4.0 * (t * t) as f64 * (d / h) as f64;
    time("layer_norm", 0.0, || {
        ops::layer_norm(&x, &ln_w, &ln_b, 1e-5).unwrap()
    });
    time("qkv linear", 2.0 * rows * d as f64 * 3.0 * d as f64, || {
        qkv_l.forward(&x).unwrap()
    });
    time("packed attention", attn_flops, || {
        ops::packed_self_attention(&qkv, h, 5, &cos, &sin, compute).unwrap()
    });
    time("o_proj + residual", 2.0 * rows * (d * d) as f64, || {
        o_l.forward_residual(&x, &x).unwrap()
    });
    time("up linear", 2.0 * rows * (d * i) as f64, || {
        up_l.forward(&x).unwrap()
    });
    time("gelu", 0.0, || ops::Unary::GeluErf.forward(&up).unwrap());
    time("down + residual", 2.0 * rows * (d * i) as f64, || {
        down_l.forward_residual(&up, &x).unwrap()
    });
    // Layout experiment: the same products with the weight stored [in, out].
    let x2 = x.reshape((b * t, d))?;
    let up2 = up.reshape((b * t, i))?;
    let wup_t = wup.t()?.contiguous()?;
    let wdown_t = wdown.t()?.contiguous()?;
    time("up, weight [in,out]", 2.0 * rows * (d * i) as f64, || {
        x2.matmul(&wup_t).unwrap()
    });
    time("down, weight [in,out]", 2.0 * rows * (d * i) as f64, || {
        up2.matmul(&wdown_t).unwrap()
    });
    time("down, weight [out,in]", 2.0 * rows * (d * i) as f64, || {
        up2.matmul(&wdown.t().unwrap()).unwrap()
    });
    Ok(())
}
