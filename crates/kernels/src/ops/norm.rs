//! Normalisations over the last dimension (LayerNorm, RMSNorm) and the per-channel affine
//! map, each optionally adding a residual in the same pass.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor, D};
use rayon::prelude::*;

use super::numerics::row_stats;
use super::{expand, fused};
use crate::cpu::{f32_slice, fast_path, CResult, F32Inputs, F32Kernel, KernelOp, CHUNK};
use crate::simd::with_best_simd;

/// LayerNorm over the last dimension with a two-pass (centred) variance, as PyTorch computes
/// it; Candle's CPU kernel uses E[x^2] - E[x]^2, which loses precision on large activations.
struct LayerNormOp {
    eps: f32,
}

impl F32Kernel<3> for LayerNormOp {
    const NAME: &'static str = "unidwm-layer-norm";
    const INPUTS: [&'static str; 3] = ["layer norm input", "layer norm weight", "layer norm bias"];

    fn forward(
        &self,
        [(x, l1), (weight, _), (bias, _)]: F32Inputs<3>,
    ) -> CResult<(CpuStorage, Shape)> {
        let dim = weight.len();
        let eps = self.eps;
        if dim == 0 || !x.len().is_multiple_of(dim) {
            candle_core::bail!("layer norm: {} values are not rows of {dim}", x.len());
        }
        // Written into fresh memory, not over zeros: zeroing it first was a pass of its own.
        let mut dst: Vec<f32> = Vec::with_capacity(x.len());
        let rows_per_task = (CHUNK / dim).max(1);
        x.par_chunks(rows_per_task * dim)
            .zip(dst.spare_capacity_mut()[..x.len()].par_chunks_mut(rows_per_task * dim))
            .for_each(|(xs, ds)| {
                with_best_simd!(
                    for (row, out) in xs.chunks_exact(dim).zip(ds.chunks_exact_mut(dim)) {
                        let (mean, inv_std) = row_stats(row, eps);
                        for (((o, v), w), b) in out.iter_mut().zip(row).zip(weight).zip(bias) {
                            o.write(((v - mean) * inv_std).mul_add(*w, *b));
                        }
                    }
                )
            });
        // SAFETY: the rows above cover all `x.len()` elements (a whole number of rows of
        // `dim`, checked first), each written once.
        unsafe { dst.set_len(x.len()) };
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }
}

/// LayerNorm over the last dimension.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> CResult<Tensor> {
    if fast_path(&[x, weight, bias]) {
        x.contiguous()?
            .apply_op3_no_bwd(weight, bias, &KernelOp(LayerNormOp { eps: eps as f32 }))
    } else if fused::applies(&[x, weight, bias]) {
        fused::norm_affine(x, bias, weight, eps, false)
    } else {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + eps)?.sqrt()?)?;
        let shape = normed.shape().clone();
        (normed * expand(weight, &shape)?)? + expand(bias, &shape)?
    }
}

/// Per-row normalisation over the last dimension, optionally followed by a residual add.
enum RowNorm {
    /// diffusers' `RMSNorm`: `x * rsqrt(mean(x^2) + eps) * weight (+ bias)`.
    Rms {
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        eps: f32,
    },
    /// `x * scale + shift` per channel (an inference BatchNorm folded into two vectors).
    Affine { scale: Vec<f32>, shift: Vec<f32> },
}

impl RowNorm {
    fn dim(&self) -> usize {
        match self {
            RowNorm::Rms { weight, .. } => weight.len(),
            RowNorm::Affine { scale, .. } => scale.len(),
        }
    }

    fn run(&self, x: &[f32], residual: Option<&[f32]>) -> Vec<f32> {
        let dim = self.dim();
        let mut dst = vec![0f32; x.len()];
        let rows_per_task = (CHUNK / dim.max(1)).max(1);
        let zero_bias = vec![0f32; dim];
        dst.par_chunks_mut(rows_per_task * dim)
            .enumerate()
            .for_each(|(task, ds)| {
                let start = task * rows_per_task * dim;
                let xs = &x[start..start + ds.len()];
                let rs = residual.map(|r| &r[start..start + ds.len()]);
                with_best_simd!(for (ri, (row, out)) in xs
                    .chunks_exact(dim)
                    .zip(ds.chunks_exact_mut(dim))
                    .enumerate()
                {
                    match self {
                        RowNorm::Rms { weight, bias, eps } => {
                            let mut lanes = [0f32; 16];
                            for chunk in row.chunks(16) {
                                for (l, v) in lanes.iter_mut().zip(chunk) {
                                    *l = v.mul_add(*v, *l);
                                }
                            }
                            let var = lanes.iter().sum::<f32>() / dim as f32;
                            let inv = 1.0 / (var + eps).sqrt();
                            let b = bias.as_deref().unwrap_or(&zero_bias);
                            for (((o, v), w), b) in out.iter_mut().zip(row).zip(weight).zip(b) {
                                *o = (v * inv).mul_add(*w, *b);
                            }
                        }
                        RowNorm::Affine { scale, shift } => {
                            for (((o, v), a), b) in out.iter_mut().zip(row).zip(scale).zip(shift) {
                                *o = v.mul_add(*a, *b);
                            }
                        }
                    }
                    if let Some(rs) = rs {
                        let r = &rs[ri * dim..(ri + 1) * dim];
                        out.iter_mut().zip(r).for_each(|(o, r)| *o += r);
                    }
                })
            });
        dst
    }
}

impl CustomOp1 for RowNorm {
    fn name(&self) -> &'static str {
        "unidwm-row-norm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "norm input")?;
        Ok((CpuStorage::F32(self.run(x, None)), layout.shape().clone()))
    }
}

impl F32Kernel<2> for RowNorm {
    const NAME: &'static str = "unidwm-row-norm-residual";
    const INPUTS: [&'static str; 2] = ["norm input", "norm residual"];

    fn forward(&self, [(x, l1), (r, _)]: F32Inputs<2>) -> CResult<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(self.run(x, Some(r))), l1.shape().clone()))
    }
}

fn row_norm_apply(x: &Tensor, op: RowNorm, residual: Option<&Tensor>) -> CResult<Tensor> {
    let x = x.contiguous()?;
    if x.dim(D::Minus1)? != op.dim() {
        candle_core::bail!("norm over {} channels applied to {:?}", op.dim(), x.dims());
    }
    match residual {
        Some(r) => {
            if r.dims() != x.dims() {
                candle_core::bail!("residual {:?} does not match {:?}", r.dims(), x.dims());
            }
            x.apply_op2_no_bwd(&r.contiguous()?, &KernelOp(op))
        }
        None => x.apply_op1_no_bwd(&op),
    }
}

fn add_residual(y: Tensor, residual: Option<&Tensor>) -> CResult<Tensor> {
    match residual {
        Some(r) => y + r,
        None => Ok(y),
    }
}

/// RMSNorm over the last dimension as diffusers computes it (mean of squares in f32, weight,
/// optional bias), then `+ residual` when given.
pub fn rms_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    eps: f64,
    residual: Option<&Tensor>,
) -> CResult<Tensor> {
    let mut all = vec![x, weight];
    all.extend(bias);
    all.extend(residual);
    if fast_path(&all) {
        let op = RowNorm::Rms {
            weight: weight.to_vec1()?,
            bias: bias.map(|b| b.to_vec1()).transpose()?,
            eps: eps as f32,
        };
        row_norm_apply(x, op, residual)
    } else {
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        let y = x
            .broadcast_div(&(var + eps)?.sqrt()?)?
            .broadcast_mul(weight)?;
        let y = match bias {
            Some(b) => (&y + expand(b, y.shape())?)?,
            None => y,
        };
        add_residual(y, residual)
    }
}

/// `x * scale + shift` over the last dimension, then `+ residual` when given.
pub fn channel_affine(
    x: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    residual: Option<&Tensor>,
) -> CResult<Tensor> {
    let mut all = vec![x, scale, shift];
    all.extend(residual);
    if fast_path(&all) {
        let op = RowNorm::Affine {
            scale: scale.to_vec1()?,
            shift: shift.to_vec1()?,
        };
        row_norm_apply(x, op, residual)
    } else {
        add_residual(x.broadcast_mul(scale)?.broadcast_add(shift)?, residual)
    }
}
