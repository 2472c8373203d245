//! Bilinear resize with `align_corners=True` on channel-last tensors.

use candle_core::{CpuStorage, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::nchw::{nchw_to_nhwc, nhwc_to_nchw};
use crate::cpu::{f32_slice, fast_path, CResult};
use crate::simd::with_best_simd;

/// Bilinear resize of `[N, H, W, C]` to `[N, h, w, C]` with `align_corners=True`, as DPT heads
/// call `F.interpolate` (Candle's NCHW kernel is single-threaded and works in f64).
pub fn resize_bilinear_align_corners(x: &Tensor, h: usize, w: usize) -> CResult<Tensor> {
    let (_, hi, wi, _) = x.dims4()?;
    if (hi, wi) == (h, w) {
        return Ok(x.clone());
    }
    if hi == 0 || wi == 0 || h == 0 || w == 0 {
        candle_core::bail!("bilinear resize: empty size {hi}x{wi} -> {h}x{w}");
    }
    if fast_path(&[x]) {
        x.contiguous()?.apply_op1_no_bwd(&BilinearOp { h, w })
    } else if x.track_op() {
        // Candle's bilinear upsampling has no backward pass: two interpolation matmuls do.
        let (n, _, _, c) = x.dims4()?;
        let rows = interpolation_matrix(hi, h, x.device())?;
        let cols = interpolation_matrix(wi, w, x.device())?;
        let y = rows
            .broadcast_matmul(&x.reshape((n, hi, wi * c))?)?
            .reshape((n, h, wi, c))?;
        let y = y.transpose(2, 3)?.broadcast_matmul(&cols.t()?)?;
        y.transpose(2, 3)?.contiguous()
    } else {
        nchw_to_nhwc(&nhwc_to_nchw(x)?.upsample_bilinear2d(h, w, true)?)
    }
}

/// `[to, from]` weights of a 1-D linear resize with `align_corners=True`.
fn interpolation_matrix(from: usize, to: usize, device: &candle_core::Device) -> CResult<Tensor> {
    let mut m = vec![0f32; to * from];
    let scale = if to > 1 {
        (from - 1) as f64 / (to - 1) as f64
    } else {
        0.0
    };
    for i in 0..to {
        let src = i as f64 * scale;
        let lo = (src.floor() as usize).min(from - 1);
        let hi = (lo + 1).min(from - 1);
        let frac = (src - lo as f64) as f32;
        m[i * from + lo] += 1.0 - frac;
        m[i * from + hi] += frac;
    }
    Tensor::from_vec(m, (to, from), device)
}

struct BilinearOp {
    h: usize,
    w: usize,
}

/// For each output index: the two input indices and the weight of the second, with
/// `align_corners=True` (output ends map onto input ends).
fn bilinear_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = if output > 1 {
        (input - 1) as f64 / (output - 1) as f64
    } else {
        0.0
    };
    (0..output)
        .map(|o| {
            let src = scale * o as f64;
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, (src - i0 as f64).clamp(0.0, 1.0) as f32)
        })
        .collect()
}

impl candle_core::CustomOp1 for BilinearOp {
    fn name(&self) -> &'static str {
        "unidwm-bilinear-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "bilinear input")?;
        let (n, hi, wi, c) = layout.shape().dims4()?;
        let (h, w) = (self.h, self.w);
        let (ys, xs) = (bilinear_taps(hi, h), bilinear_taps(wi, w));
        let mut out = vec![0f32; n * h * w * c];
        out.par_chunks_mut(w * c).enumerate().for_each(|(r, row)| {
            let (img, y) = (r / h, r % h);
            let (y0, y1, fy) = ys[y];
            let src = &x[img * hi * wi * c..(img + 1) * hi * wi * c];
            let (top, bottom) = (&src[y0 * wi * c..], &src[y1 * wi * c..]);
            with_best_simd!(for (o, &(x0, x1, fx)) in row.chunks_exact_mut(c).zip(&xs) {
                let (a, b) = (&top[x0 * c..x0 * c + c], &top[x1 * c..x1 * c + c]);
                let (p, q) = (&bottom[x0 * c..x0 * c + c], &bottom[x1 * c..x1 * c + c]);
                let corners = a.iter().zip(b).zip(p.iter().zip(q));
                for (o, ((a, b), (p, q))) in o.iter_mut().zip(corners) {
                    let t = a * (1.0 - fx) + b * fx;
                    let u = p * (1.0 - fx) + q * fx;
                    *o = t * (1.0 - fy) + u * fy;
                }
            })
        });
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, w, c])))
    }
}
