//! Fused kernels with backward passes, for training on the CPU.
//!
//! Composed from Candle operations, one DiT block is about sixty graph nodes over activations of
//! a whole batch: a LayerNorm alone is nine (mean, centre, square, mean, add, sqrt, divide, and
//! the affine's two broadcasts), the AdaLN modulation four more, and the attention's head split
//! and merge a dozen reshapes, permutes and copies. Candle's backward pass allocates a zeroed
//! gradient for every node and adds into it, so each node costs several passes over memory; in
//! a frame-DiT training step that was most of the time beside the GEMMs (`perf`). Each op here
//! is one node whose backward pass is one kernel:
//! - [`norm_affine`]: LayerNorm followed by a per-row affine, `xhat * (1 + scale) + shift`
//!   (AdaLN) or `xhat * weight + bias` (LayerNorm), the affine broadcast over rows;
//! - [`gated_residual`]: `x + h * gate`, the gate broadcast over rows (AdaLN-Zero);
//! - [`qkv_attention`]: multi-head scaled-dot-product attention read straight from the packed
//!   `qkv` projection `[N, S, 3D]`, written head-merged as `[N, S, D]`.
//!
//! The composed forms in [`crate::ops`] and `unidwm_models::blocks` stay the reference: the
//! tests check these gradients against them.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::simd::with_best_simd;

use super::expand::{sum_mid, Blocks};
use super::numerics::{row_stats, softmax_visible};
use crate::bf16::{self, StridedMatrix};
use crate::cpu::{f32_slice, with_f32, CResult, F32Inputs, F32Kernel, KernelOp, SendPtr};
use crate::precision::Compute;

/// Rows per parallel task of the row-wise kernels.
const ROWS_PER_TASK: usize = 64;

/// Whether a fused training op applies: every tensor an f32 CPU tensor, at least one of them
/// tracked for gradients (untracked calls take the inference kernels).
pub fn applies(tensors: &[&Tensor]) -> bool {
    runs_on(tensors) && tensors.iter().any(|t| t.track_op())
}

/// Whether the fused kernels can run these tensors: every one an f32 CPU tensor. Inference
/// takes [`norm_affine`] and [`gated_residual`] too: composed from Candle operations, a
/// modulated LayerNorm is five passes over memory and a gated residual three, each with an
/// allocation of its own, where these are one.
pub fn runs_on(tensors: &[&Tensor]) -> bool {
    tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32)
}

fn tensor(data: Vec<f32>, shape: &Shape) -> CResult<Tensor> {
    Tensor::from_vec(data, shape, &candle_core::Device::Cpu)
}

/// How a per-row vector (`[..., 1, ..., D]`) broadcasts over the rows of `x` (`[..., D]`): its
/// [`Blocks`], with whole rows in `inner`.
fn row_blocks(x: &Tensor, v: &Tensor, what: &str) -> CResult<Blocks> {
    let dim = x.dim(candle_core::D::Minus1)?;
    let blocks = if v.dims() == x.dims() {
        Some(Blocks {
            outer: x.elem_count() / dim.max(1),
            mid: 1,
            inner: dim,
        })
    } else {
        Blocks::of(v.dims(), x.dims())
    };
    match blocks {
        Some(b)
            if dim > 0 && b.inner.is_multiple_of(dim) && v.dim(candle_core::D::Minus1)? == dim =>
        {
            Ok(b)
        }
        _ => candle_core::bail!(
            "{what}: {:?} does not broadcast over the rows of {:?}",
            v.dims(),
            x.dims()
        ),
    }
}

/// Where the broadcast vector of row `row` starts (`dim` elements per row).
#[inline]
fn vector_offset(b: Blocks, row: usize, dim: usize) -> usize {
    let e = row * dim;
    (e / (b.mid * b.inner)) * b.inner + e % b.inner
}

/// The backward kernels' row loop: for every row of `dim` elements of `a` and `b` (same
/// length), `f(vector_offset, out_a, out_b, a, b)` fills that row of two outputs, in parallel
/// tasks of [`ROWS_PER_TASK`] rows. `f` picks its own SIMD level: a closure called from a
/// `with_best_simd` body is not compiled with its features.
fn map_rows2(
    dim: usize,
    blocks: Blocks,
    (a, b): (&[f32], &[f32]),
    f: impl Fn(usize, &mut [f32], &mut [f32], &[f32], &[f32]) + Sync,
) -> (Vec<f32>, Vec<f32>) {
    let chunk = ROWS_PER_TASK * dim;
    let (mut out_a, mut out_b) = (vec![0f32; a.len()], vec![0f32; a.len()]);
    out_a
        .par_chunks_mut(chunk)
        .zip(out_b.par_chunks_mut(chunk))
        .zip(a.par_chunks(chunk).zip(b.par_chunks(chunk)))
        .enumerate()
        .for_each(|(task, ((oa, ob), (a, b)))| {
            for (i, ((oa, ob), (a, b))) in oa
                .chunks_exact_mut(dim)
                .zip(ob.chunks_exact_mut(dim))
                .zip(a.chunks_exact(dim).zip(b.chunks_exact(dim)))
                .enumerate()
            {
                f(
                    vector_offset(blocks, task * ROWS_PER_TASK + i, dim),
                    oa,
                    ob,
                    a,
                    b,
                );
            }
        });
    (out_a, out_b)
}

/// `LayerNorm(x) * s + shift` with `s = 1 + scale` (AdaLN) or `s = scale` (a LayerNorm's own
/// weight), `shift` and `scale` broadcast over the rows of `x`.
struct NormAffine {
    eps: f32,
    one_plus: bool,
    blocks: Blocks,
}

impl NormAffine {
    #[inline(always)]
    fn factor(&self, scale: f32) -> f32 {
        if self.one_plus {
            1.0 + scale
        } else {
            scale
        }
    }
}

impl F32Kernel<3> for NormAffine {
    const NAME: &'static str = "unidwm-norm-affine";
    const INPUTS: [&'static str; 3] = ["norm input", "norm shift", "norm scale"];

    fn forward(
        &self,
        [(x, l1), (shift, _), (scale, _)]: F32Inputs<3>,
    ) -> CResult<(CpuStorage, Shape)> {
        let dim = l1.dims()[l1.dims().len() - 1];
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ROWS_PER_TASK * dim)
            .zip(x.par_chunks(ROWS_PER_TASK * dim))
            .enumerate()
            .for_each(|(task, (out, x))| {
                with_best_simd!(for (i, (o, row)) in out
                    .chunks_exact_mut(dim)
                    .zip(x.chunks_exact(dim))
                    .enumerate()
                {
                    let at = vector_offset(self.blocks, task * ROWS_PER_TASK + i, dim);
                    let (sh, sc) = (&shift[at..at + dim], &scale[at..at + dim]);
                    let (mean, inv_std) = row_stats(row, self.eps);
                    for (((o, v), s), b) in o.iter_mut().zip(row).zip(sc).zip(sh) {
                        *o = (v - mean) * inv_std * self.factor(*s) + b;
                    }
                })
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn backward(
        &self,
        [x, shift, scale]: [&Tensor; 3],
        grad: &Tensor,
    ) -> CResult<[Option<Tensor>; 3]> {
        let dim = x.dim(candle_core::D::Minus1)?;
        let (dx, xhat_dy) = with_f32(x, "norm input", |x| {
            with_f32(scale, "norm scale", |scale| {
                with_f32(grad, "norm gradient", |dy| {
                    Ok(map_rows2(
                        dim,
                        self.blocks,
                        (x, dy),
                        |at, dx, xd, row, dy| {
                            with_best_simd!({
                                let sc = &scale[at..at + dim];
                                let (mean, inv_std) = row_stats(row, self.eps);
                                // dx = inv_std (g - mean(g) - xhat mean(g xhat)), g = dy s.
                                let (mut g_sum, mut gx_sum) = (0f32, 0f32);
                                for (((xd, v), d), s) in xd.iter_mut().zip(row).zip(dy).zip(sc) {
                                    let xhat = (v - mean) * inv_std;
                                    let g = d * self.factor(*s);
                                    g_sum += g;
                                    gx_sum += g * xhat;
                                    *xd = xhat * d;
                                }
                                let (g_mean, gx_mean) = (g_sum / dim as f32, gx_sum / dim as f32);
                                for (((o, v), d), s) in dx.iter_mut().zip(row).zip(dy).zip(sc) {
                                    let xhat = (v - mean) * inv_std;
                                    let g = d * self.factor(*s);
                                    *o = inv_std * (g - g_mean - xhat * gx_mean);
                                }
                            })
                        },
                    ))
                })
            })
        })?;
        let d_shift = with_f32(grad, "norm gradient", |dy| sum_mid(dy, self.blocks))?;
        let d_scale = sum_mid(&xhat_dy, self.blocks)?;
        Ok([
            Some(tensor(dx, x.shape())?),
            Some(tensor(d_shift, shift.shape())?),
            Some(tensor(d_scale, scale.shape())?),
        ])
    }
}

/// `LayerNorm(x) * (1 + scale) + shift` (`one_plus`) or `LayerNorm(x) * scale + shift`, with
/// `shift` and `scale` broadcast over the rows of `x`; one graph node. See [`applies`].
pub fn norm_affine(
    x: &Tensor,
    shift: &Tensor,
    scale: &Tensor,
    eps: f64,
    one_plus: bool,
) -> CResult<Tensor> {
    let blocks = row_blocks(x, scale, "norm scale")?;
    if row_blocks(x, shift, "norm shift")? != blocks {
        candle_core::bail!(
            "norm shift {:?} and scale {:?} differ",
            shift.dims(),
            scale.dims()
        );
    }
    x.contiguous()?.apply_op3(
        &shift.contiguous()?,
        &scale.contiguous()?,
        KernelOp(NormAffine {
            eps: eps as f32,
            one_plus,
            blocks,
        }),
    )
}

/// `x + h * gate`, `gate` broadcast over the rows of `h`.
struct GatedResidual {
    blocks: Blocks,
}

impl F32Kernel<3> for GatedResidual {
    const NAME: &'static str = "unidwm-gated-residual";
    const INPUTS: [&'static str; 3] = ["residual", "gated branch", "gate"];

    fn forward(&self, [(x, l1), (h, l2), (gate, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        if x.len() != h.len() {
            candle_core::bail!("gated residual: {:?} and {:?} differ", l1.dims(), l2.dims());
        }
        let dim = l2.dims()[l2.dims().len() - 1];
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ROWS_PER_TASK * dim)
            .zip(
                x.par_chunks(ROWS_PER_TASK * dim)
                    .zip(h.par_chunks(ROWS_PER_TASK * dim)),
            )
            .enumerate()
            .for_each(|(task, (out, (x, h)))| {
                with_best_simd!(for (i, (o, (x, h))) in out
                    .chunks_exact_mut(dim)
                    .zip(x.chunks_exact(dim).zip(h.chunks_exact(dim)))
                    .enumerate()
                {
                    let at = vector_offset(self.blocks, task * ROWS_PER_TASK + i, dim);
                    for (((o, x), h), g) in o.iter_mut().zip(x).zip(h).zip(&gate[at..at + dim]) {
                        *o = x + h * g;
                    }
                })
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn backward(&self, [_x, h, gate]: [&Tensor; 3], grad: &Tensor) -> CResult<[Option<Tensor>; 3]> {
        let dim = h.dim(candle_core::D::Minus1)?;
        let (dh, h_dy) = with_f32(h, "gated branch", |h| {
            with_f32(gate, "gate", |gate| {
                with_f32(grad, "gated residual gradient", |dy| {
                    Ok(map_rows2(dim, self.blocks, (h, dy), |at, dh, hd, h, dy| {
                        with_best_simd!({
                            let g = &gate[at..at + dim];
                            for ((((dh, hd), h), d), g) in
                                dh.iter_mut().zip(hd.iter_mut()).zip(h).zip(dy).zip(g)
                            {
                                *dh = d * g;
                                *hd = d * h;
                            }
                        })
                    }))
                })
            })
        })?;
        let d_gate = sum_mid(&h_dy, self.blocks)?;
        Ok([
            Some(grad.contiguous()?),
            Some(tensor(dh, h.shape())?),
            Some(tensor(d_gate, gate.shape())?),
        ])
    }
}

/// `x + h * gate`, `gate` broadcast over the rows of `h`; one graph node. See [`applies`].
pub fn gated_residual(x: &Tensor, h: &Tensor, gate: &Tensor) -> CResult<Tensor> {
    if x.dims() != h.dims() {
        candle_core::bail!("gated residual: {:?} and {:?} differ", x.dims(), h.dims());
    }
    let blocks = row_blocks(h, gate, "gate")?;
    x.contiguous()?.apply_op3(
        &h.contiguous()?,
        &gate.contiguous()?,
        KernelOp(GatedResidual { blocks }),
    )
}

/// Multi-head attention on a packed projection: `qkv` `[N, S, 3D]` holds per token the
/// queries, keys and values of `heads` heads (`[3, H, D / H]`, the layout of a `qkv` linear
/// layer); the output is `[N, S, D]` with the heads side by side.
struct QkvAttention {
    heads: usize,
    scale: f32,
    causal: bool,
}

/// Shapes of one [`QkvAttention`] call.
#[derive(Clone, Copy)]
struct QkvShape {
    batch: usize,
    tokens: usize,
    dim: usize,
    head_dim: usize,
}

impl QkvShape {
    /// Offset of head `h` of sequence `n` in `qkv` for part `part` (0 q, 1 k, 2 v).
    fn qkv_offset(self, n: usize, h: usize, part: usize) -> usize {
        n * self.tokens * 3 * self.dim + part * self.dim + h * self.head_dim
    }

    fn out_offset(self, n: usize, h: usize) -> usize {
        n * self.tokens * self.dim + h * self.head_dim
    }
}

/// `dst = beta * lhs rhs` for small strided matrices, on one thread (the callers run one
/// head per task). Strides are (column, row).
#[allow(clippy::too_many_arguments)]
unsafe fn small_gemm(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    (dst_cs, dst_rs): (isize, isize),
    lhs: *const f32,
    (lhs_cs, lhs_rs): (isize, isize),
    rhs: *const f32,
    (rhs_cs, rhs_rs): (isize, isize),
    beta: f32,
) {
    bf16::matmul(
        Compute::F32,
        m,
        n,
        k,
        StridedMatrix::new(dst, dst_cs, dst_rs),
        false,
        StridedMatrix::new(lhs, lhs_cs, lhs_rs),
        StridedMatrix::new(rhs, rhs_cs, rhs_rs),
        0.0,
        beta,
        gemm::Parallelism::None,
    );
}

impl QkvAttention {
    fn shape(&self, dims: &[usize]) -> CResult<QkvShape> {
        let r = dims.len();
        if r < 2 || !dims[r - 1].is_multiple_of(3 * self.heads) {
            candle_core::bail!("qkv attention: {dims:?} is not [..., S, 3 x heads x head_dim]");
        }
        let dim = dims[r - 1] / 3;
        Ok(QkvShape {
            batch: dims[..r - 2].iter().product(),
            tokens: dims[r - 2],
            dim,
            head_dim: dim / self.heads,
        })
    }

    /// Softmax of `scale q k^T` (causal: query i sees keys `..= i`) into `p` (`S x S`).
    ///
    /// # Safety
    /// `qkv` must hold the sequence's packed projection at the offsets of `sh`.
    unsafe fn probabilities(
        &self,
        sh: QkvShape,
        qkv: *const f32,
        n: usize,
        h: usize,
        p: &mut [f32],
    ) {
        let (s, stride) = (sh.tokens, 3 * sh.dim as isize);
        small_gemm(
            (s, s, sh.head_dim),
            p.as_mut_ptr(),
            (1, s as isize),
            qkv.add(sh.qkv_offset(n, h, 0)),
            (1, stride),
            qkv.add(sh.qkv_offset(n, h, 1)),
            (stride, 1),
            self.scale,
        );
        with_best_simd!(for (i, row) in p.chunks_exact_mut(s).enumerate() {
            let visible = if self.causal { i + 1 } else { s };
            softmax_visible(row, visible);
        });
    }
}

impl CustomOp1 for QkvAttention {
    fn name(&self) -> &'static str {
        "unidwm-qkv-attention"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let qkv = f32_slice(storage, layout, "attention qkv")?;
        let sh = self.shape(layout.dims())?;
        let (s, stride) = (sh.tokens, 3 * sh.dim as isize);
        let mut out = vec![0f32; sh.batch * s * sh.dim];
        let dst = SendPtr(out.as_mut_ptr());
        (0..sh.batch * self.heads).into_par_iter().for_each_init(
            || vec![0f32; s * s],
            |p, task| {
                let (n, h) = (task / self.heads, task % self.heads);
                // SAFETY: offsets stay inside `qkv` and `out` (sizes from `sh`); each task
                // writes only its own head's columns of its own sequence.
                unsafe {
                    self.probabilities(sh, qkv.as_ptr(), n, h, p);
                    small_gemm(
                        (s, sh.head_dim, s),
                        dst.get().add(sh.out_offset(n, h)),
                        (1, sh.dim as isize),
                        p.as_ptr(),
                        (1, s as isize),
                        qkv.as_ptr().add(sh.qkv_offset(n, h, 2)),
                        (1, stride),
                        1.0,
                    );
                }
            },
        );
        let mut dims = layout.dims().to_vec();
        *dims.last_mut().expect("rank >= 2") = sh.dim;
        Ok((CpuStorage::F32(out), Shape::from_dims(&dims)))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        let sh = self.shape(qkv.dims())?;
        let (s, hd) = (sh.tokens, sh.head_dim);
        let stride = 3 * sh.dim as isize;
        let d_qkv = with_f32(qkv, "attention qkv", |qkv| {
            with_f32(grad, "attention gradient", |d_out| {
                let mut d_qkv = vec![0f32; qkv.len()];
                let dst = SendPtr(d_qkv.as_mut_ptr());
                (0..sh.batch * self.heads).into_par_iter().for_each_init(
                    || (vec![0f32; s * s], vec![0f32; s * s]),
                    |(p, dp), task| {
                        let (n, h) = (task / self.heads, task % self.heads);
                        let d_o = d_out[sh.out_offset(n, h)..].as_ptr();
                        let out_rs = sh.dim as isize;
                        // SAFETY: as in the forward pass; each task writes only its own
                        // head's q, k and v columns of its own sequence in `d_qkv`.
                        unsafe {
                            self.probabilities(sh, qkv.as_ptr(), n, h, p);
                            // dV = P^T dO
                            small_gemm(
                                (s, hd, s),
                                dst.get().add(sh.qkv_offset(n, h, 2)),
                                (1, stride),
                                p.as_ptr(),
                                (s as isize, 1),
                                d_o,
                                (1, out_rs),
                                1.0,
                            );
                            // dP = dO V^T
                            small_gemm(
                                (s, s, hd),
                                dp.as_mut_ptr(),
                                (1, s as isize),
                                d_o,
                                (1, out_rs),
                                qkv.as_ptr().add(sh.qkv_offset(n, h, 2)),
                                (stride, 1),
                                1.0,
                            );
                            // dS = P (dP - rowsum(dP P)); masked entries have P = 0.
                            for (pr, dr) in p.chunks_exact(s).zip(dp.chunks_exact_mut(s)) {
                                let dot: f32 = pr.iter().zip(dr.iter()).map(|(a, b)| a * b).sum();
                                for (d, p) in dr.iter_mut().zip(pr) {
                                    *d = p * (*d - dot);
                                }
                            }
                            // dQ = scale dS K, dK = scale dS^T Q
                            small_gemm(
                                (s, hd, s),
                                dst.get().add(sh.qkv_offset(n, h, 0)),
                                (1, stride),
                                dp.as_ptr(),
                                (1, s as isize),
                                qkv.as_ptr().add(sh.qkv_offset(n, h, 1)),
                                (1, stride),
                                self.scale,
                            );
                            small_gemm(
                                (s, hd, s),
                                dst.get().add(sh.qkv_offset(n, h, 1)),
                                (1, stride),
                                dp.as_ptr(),
                                (s as isize, 1),
                                qkv.as_ptr().add(sh.qkv_offset(n, h, 0)),
                                (1, stride),
                                self.scale,
                            );
                        }
                    },
                );
                Ok(d_qkv)
            })
        })?;
        Ok(Some(tensor(d_qkv, qkv.shape())?))
    }
}

/// Multi-head self-attention read from a packed projection `qkv` `[..., S, 3D]` (per token
/// `[3, heads, D / heads]`), returning `[..., S, D]` with the heads side by side: the
/// composed split, attention and merge of `unidwm_models::blocks::Attention` as one node.
/// `causal`: token i sees tokens `..= i`. See [`applies`].
pub fn qkv_attention(qkv: &Tensor, heads: usize, scale: f64, causal: bool) -> CResult<Tensor> {
    qkv.contiguous()?.apply_op1(QkvAttention {
        heads,
        scale: scale as f32,
        causal,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn var(dims: &[usize], seed: u64) -> Var {
        let data = unidwm_core::rng::Rng::new(seed).normals(dims.iter().product());
        Var::from_tensor(&Tensor::from_vec(data, dims, &Device::Cpu).unwrap()).unwrap()
    }

    /// Gradients of `sum((f(vars) * w)^2)` for a fixed random `w`: every output element gets
    /// its own weight, so a wrongly summed or misplaced gradient shows.
    fn grads(vars: &[&Var], out: &Tensor, w: &Tensor) -> Vec<Tensor> {
        let g = (out * w)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        vars.iter()
            .map(|v| g.get(v.as_tensor()).unwrap().clone())
            .collect()
    }

    fn assert_close(ours: &Tensor, theirs: &Tensor, what: &str) {
        crate::testing::assert_close(ours, theirs, 2e-5, what);
    }

    fn reference_norm(x: &Tensor, shift: &Tensor, scale: &Tensor, one_plus: bool) -> Tensor {
        let mean = x.mean_keepdim(D::Minus1).unwrap();
        let c = x.broadcast_sub(&mean).unwrap();
        let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let xhat = c
            .broadcast_div(&(var + 1e-6).unwrap().sqrt().unwrap())
            .unwrap();
        let s = if one_plus {
            (scale + 1.0).unwrap()
        } else {
            scale.clone()
        };
        xhat.broadcast_mul(&s)
            .unwrap()
            .broadcast_add(shift)
            .unwrap()
    }

    /// AdaLN over frames (`[B, F, 1, D]` over `[B, F, T, D]`), over tokens of the temporal
    /// layout (`[B, 1, F, D]` over `[B, T, F, D]`) and a LayerNorm's own `[D]` affine.
    #[test]
    fn norm_affine_matches_the_composed_norm_and_its_gradients() {
        let cases: [(&[usize], &[usize], bool); 3] = [
            (&[2, 3, 70, 16], &[2, 3, 1, 16], true),
            (&[2, 5, 3, 16], &[2, 1, 3, 16], true),
            (&[300, 24], &[24], false),
        ];
        for (seed, (xd, vd, one_plus)) in cases.into_iter().enumerate() {
            let seed = 10 * seed as u64;
            let (x, shift, scale) = (var(xd, seed), var(vd, seed + 1), var(vd, seed + 2));
            let w = var(xd, seed + 3).as_tensor().detach();
            let ours = norm_affine(&x, &shift, &scale, 1e-6, one_plus).unwrap();
            let theirs = reference_norm(&x, &shift, &scale, one_plus);
            assert_close(&ours, &theirs, "forward");
            let vars = [&x, &shift, &scale];
            for (i, (a, b)) in grads(&vars, &ours, &w)
                .iter()
                .zip(grads(&vars, &theirs, &w))
                .enumerate()
            {
                assert_eq!(a.dims(), vars[i].dims());
                assert_close(a, &b, &format!("{xd:?} gradient {i}"));
            }
        }
    }

    #[test]
    fn gated_residual_matches_the_composed_form_and_its_gradients() {
        let (x, h, gate) = (
            var(&[2, 5, 3, 16], 1),
            var(&[2, 5, 3, 16], 2),
            var(&[2, 1, 3, 16], 3),
        );
        let w = var(&[2, 5, 3, 16], 4).as_tensor().detach();
        let ours = gated_residual(&x, &h, &gate).unwrap();
        let theirs = (x.as_tensor() + h.broadcast_mul(&gate).unwrap()).unwrap();
        assert_close(&ours, &theirs, "forward");
        let vars = [&x, &h, &gate];
        for (i, (a, b)) in grads(&vars, &ours, &w)
            .iter()
            .zip(grads(&vars, &theirs, &w))
            .enumerate()
        {
            assert_close(a, &b, &format!("gradient {i}"));
        }
    }

    /// Against the composed split, `softmax(q k^T / sqrt(d)) v` and merge, causal or not.
    #[test]
    fn qkv_attention_matches_the_composed_attention_and_its_gradients() {
        let (n, s, heads, hd) = (3, 7, 2, 8);
        let d = heads * hd;
        for causal in [false, true] {
            let qkv = var(&[n, s, 3 * d], 7 + causal as u64);
            let w = var(&[n, s, d], 9).as_tensor().detach();
            let scale = 1.0 / (hd as f64).sqrt();
            let ours = qkv_attention(&qkv, heads, scale, causal).unwrap();
            let parts = qkv
                .reshape((n, s, 3, heads, hd))
                .unwrap()
                .permute((2, 0, 3, 1, 4))
                .unwrap();
            let part = |i: usize| parts.get(i).unwrap().contiguous().unwrap();
            let theirs = super::super::attention::attention(
                &part(0),
                &part(1),
                &part(2),
                scale,
                causal,
                Compute::F32,
            )
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((n, s, d))
            .unwrap();
            assert_close(&ours, &theirs, "forward");
            let (a, b) = (
                &grads(&[&qkv], &ours, &w)[0],
                &grads(&[&qkv], &theirs, &w)[0],
            );
            assert_close(a, b, &format!("gradient, causal {causal}"));
        }
    }
}
