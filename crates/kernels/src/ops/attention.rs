//! Scaled-dot-product attention (plain and causal) and DINOv3's packed self-attention with
//! rotary embeddings on the patch tokens.

use candle_core::{CpuStorage, Shape, Tensor, D};
use rayon::prelude::*;

use crate::simd::with_best_simd;

use super::numerics::softmax_numerators;
use crate::bf16::gemm::BLOCK_WIDTH;
use crate::bf16::{self, StridedMatrix};
use crate::cpu::{fast_path, CResult, F32Inputs, F32Kernel, KernelOp, SendPtr};
use crate::precision::Compute;

/// Scaled dot-product attention over `[..., T, d]` queries and `[..., S, d]` keys / values,
/// one task per leading index, each running its own small GEMMs (no cross-thread split of
/// tiny matrices).
struct AttentionOp {
    scale: f32,
    causal: bool,
    compute: Compute,
}

impl F32Kernel<3> for AttentionOp {
    const NAME: &'static str = "unidwm-attention";
    const INPUTS: [&'static str; 3] = ["attention queries", "attention keys", "attention values"];

    fn forward(&self, [(q, l1), (k, l2), (v, l3)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        let qd = l1.dims();
        let r = qd.len();
        let (t, d) = (qd[r - 2], qd[r - 1]);
        let s = l2.dims()[r - 2];
        let dv = l3.dims()[r - 1];
        let batch = q.len() / (t * d).max(1);
        let mut out = vec![0f32; batch * t * dv];
        let (scale, causal) = (self.scale, self.causal);
        out.par_chunks_mut(t * dv).enumerate().for_each_init(
            || (vec![0f32; t * s], vec![0f32; t]),
            |(scores, inv_sums), (bi, o)| {
                let qb = &q[bi * t * d..(bi + 1) * t * d];
                let kb = &k[bi * s * d..(bi + 1) * s * d];
                let vb = &v[bi * s * dv..(bi + 1) * s * dv];
                // SAFETY: buffers are contiguous row-major with the sizes used below.
                unsafe {
                    bf16::matmul(
                        self.compute,
                        t,
                        s,
                        d,
                        StridedMatrix::new(scores.as_mut_ptr(), 1, s as isize),
                        false,
                        StridedMatrix::new(qb.as_ptr(), 1, d as isize),
                        StridedMatrix::new(kb.as_ptr(), d as isize, 1),
                        0.0,
                        scale,
                        gemm::Parallelism::None,
                    );
                }
                with_best_simd!(for (i, row) in scores.chunks_exact_mut(s).enumerate() {
                    // Query i sees keys up to i + (s - t) when causal.
                    let visible = if causal { (i + 1 + s - t).min(s) } else { s };
                    inv_sums[i] = softmax_numerators(row, visible);
                });
                // SAFETY: as above.
                unsafe {
                    bf16::matmul(
                        self.compute,
                        t,
                        dv,
                        s,
                        StridedMatrix::new(o.as_mut_ptr(), 1, dv as isize),
                        false,
                        StridedMatrix::new(scores.as_ptr(), 1, s as isize),
                        StridedMatrix::new(vb.as_ptr(), 1, dv as isize),
                        0.0,
                        1.0,
                        gemm::Parallelism::None,
                    );
                }
                // SAFETY: `o` is this task's t x dv block.
                unsafe { normalise_rows(o.as_mut_ptr(), dv, dv, inv_sums) };
            },
        );
        let mut out_dims = qd.to_vec();
        out_dims[r - 1] = dv;
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}

/// The precision of an attention's products for `t` queries and `s` keys of `head_dim`
/// values: f32 below 16 queries or keys (temporal attention over a few frames), where a
/// 32 x 32 bf16 block would be under half full and packing costs more than f32 multiplies,
/// and f32 for a head width that the bf16 blocks do not divide (the k of q k^T and the columns
/// of p v), which pads to whole blocks: the trajectory DiT's heads of 42, padded to 64, ran
/// slower in bf16 than in f32 (`dit_ops_bench`, Zen 5: 1.39 ms against 1.27 per block).
pub(super) fn products_compute(t: usize, s: usize, head_dim: usize, compute: Compute) -> Compute {
    if t < 16 || s < 16 || !head_dim.is_multiple_of(BLOCK_WIDTH) {
        Compute::F32
    } else {
        compute
    }
}

/// softmax(q k^T * scale [+ causal mask]) v. `causal` lets query i see keys `..= i + S - T`.
/// `compute` picks the GEMMs' precision (f32 below 16 queries or keys whatever it says).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
    compute: Compute,
) -> CResult<Tensor> {
    if q.rank() < 2 || q.rank() != k.rank() || q.rank() != v.rank() {
        candle_core::bail!("attention: q, k, v must have the same rank >= 2");
    }
    if fast_path(&[q, k, v]) {
        let (t, s) = (q.dim(D::Minus2)?, k.dim(D::Minus2)?);
        let compute = products_compute(t, s, q.dim(D::Minus1)?, compute);
        q.contiguous()?.apply_op3_no_bwd(
            &k.contiguous()?,
            &v.contiguous()?,
            &KernelOp(AttentionOp {
                scale: scale as f32,
                causal,
                compute,
            }),
        )
    } else {
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let scores = if causal {
            let (t, s) = (q.dim(D::Minus2)?, k.dim(D::Minus2)?);
            let mask: Vec<f32> = (0..t)
                .flat_map(|i| {
                    (0..s).map(move |j| {
                        if j <= i + s - t {
                            0.0
                        } else {
                            f32::NEG_INFINITY
                        }
                    })
                })
                .collect();
            let mask = Tensor::from_vec(mask, (t, s), q.device())?.to_dtype(scores.dtype())?;
            scores.broadcast_add(&mask)?
        } else {
            scores
        };
        // Candle's fused softmax has no backward pass; the composed one is used for training.
        let probs = if scores.track_op() {
            candle_nn::ops::softmax(&scores, D::Minus1)?
        } else {
            candle_nn::ops::softmax_last_dim(&scores)?
        };
        probs.matmul(v)
    }
}

/// Multi-head self-attention straight from a packed `[B, T, 3*D]` q|k|v projection, with
/// rotate-half rotary embeddings on all tokens from `prefix` on, writing `[B, T, D]` with heads
/// side by side. One fused pass per (batch, head): no head split, RoPE or transpose copies.
struct PackedSelfAttentionOp {
    num_heads: usize,
    /// Tokens before the rotated ones (all `T`: no rotary embeddings).
    prefix: usize,
    scale: f32,
    /// Token i sees tokens `..= i`.
    causal: bool,
    compute: Compute,
}

impl PackedSelfAttentionOp {
    /// Rotates rows `prefix..` of `rows` (`[T, hd]`) in place: `x * cos + rotate_half(x) * sin`.
    fn rope(&self, rows: &mut [f32], hd: usize, cos: &[f32], sin: &[f32]) {
        let half = hd / 2;
        for (p, row) in rows.chunks_exact_mut(hd).skip(self.prefix).enumerate() {
            let (c, s) = (&cos[p * hd..(p + 1) * hd], &sin[p * hd..(p + 1) * hd]);
            for j in 0..half {
                let (x1, x2) = (row[j], row[j + half]);
                row[j] = x1 * c[j] - x2 * s[j];
                row[j + half] = x2 * c[j + half] + x1 * s[j + half];
            }
        }
    }
}

impl F32Kernel<3> for PackedSelfAttentionOp {
    const NAME: &'static str = "unidwm-packed-self-attention";
    const INPUTS: [&'static str; 3] = ["packed qkv", "rope cos", "rope sin"];

    fn forward(
        &self,
        [(qkv, l1), (cos, l2), (sin, l3)]: F32Inputs<3>,
    ) -> CResult<(CpuStorage, Shape)> {
        let (b, t, d3) = l1.shape().dims3()?;
        let d = d3 / 3;
        let h = self.num_heads;
        let hd = d / h;
        if l2.dims() != [t - self.prefix, hd] || l3.dims() != l2.dims() {
            candle_core::bail!(
                "packed attention: rope tables must be [{}, {hd}]",
                t - self.prefix
            );
        }
        // Every element is written below (each head's t x hd block of every batch), so the
        // output is not zeroed first.
        let mut out: Vec<f32> = Vec::with_capacity(b * t * d);
        let out_ptr = SendPtr(out.as_mut_ptr());
        (0..b * h).into_par_iter().for_each(|task| {
            with_scratch(2 * t * hd + t * t + t, |scratch| {
                let (q, rest) = scratch.split_at_mut(t * hd);
                let (k, rest) = rest.split_at_mut(t * hd);
                let (scores, inv_sums) = rest.split_at_mut(t * t);
                let (bi, hi) = (task / h, task % h);
                let base = bi * t * d3;
                for r in 0..t {
                    let row = base + r * d3 + hi * hd;
                    q[r * hd..(r + 1) * hd].copy_from_slice(&qkv[row..row + hd]);
                    k[r * hd..(r + 1) * hd].copy_from_slice(&qkv[row + d..row + d + hd]);
                }
                self.rope(q, hd, cos, sin);
                self.rope(k, hd, cos, sin);
                // SAFETY: q, k and scores are contiguous row-major [t, hd], [t, hd], [t, t].
                unsafe {
                    bf16::matmul(
                        self.compute,
                        t,
                        t,
                        hd,
                        StridedMatrix::new(scores.as_mut_ptr(), 1, t as isize),
                        false,
                        StridedMatrix::new(q.as_ptr(), 1, hd as isize),
                        StridedMatrix::new(k.as_ptr(), hd as isize, 1),
                        0.0,
                        self.scale,
                        gemm::Parallelism::None,
                    );
                }
                let causal = self.causal;
                with_best_simd!(for (i, row) in scores.chunks_exact_mut(t).enumerate() {
                    inv_sums[i] = softmax_numerators(row, if causal { i + 1 } else { t });
                });
                // SAFETY: v is read in place with row stride 3D; this task alone writes the
                // [t, hd] block of `out` at rows of batch bi, columns of head hi.
                let rows = unsafe {
                    let v = qkv.as_ptr().add(base + 2 * d + hi * hd);
                    let dst = { out_ptr }.0.add(bi * t * d + hi * hd);
                    bf16::matmul(
                        self.compute,
                        t,
                        hd,
                        t,
                        StridedMatrix::new(dst, 1, d as isize),
                        false,
                        StridedMatrix::new(scores.as_ptr(), 1, t as isize),
                        StridedMatrix::new(v, 1, d3 as isize),
                        0.0,
                        1.0,
                        gemm::Parallelism::None,
                    );
                    dst
                };
                // SAFETY: the t rows of hd values at `rows`, d apart, are this task's block,
                // written by the product above.
                unsafe { normalise_rows(rows, d, hd, inv_sums) };
            })
        });
        // SAFETY: the b x h tasks wrote every element (see above).
        unsafe { out.set_len(b * t * d) };
        Ok((CpuStorage::F32(out), Shape::from_dims(&[b, t, d])))
    }
}

/// Scales row `i`, the `width` values at `first + i * stride`, by `inv_sums[i]`: the softmax
/// normalisation of [`softmax_numerators`], on attention's output.
///
/// # Safety
/// Each of the `inv_sums.len()` rows is initialised and written by no one else meanwhile
/// (the memory between them may be another task's).
#[inline(always)]
unsafe fn normalise_rows(first: *mut f32, stride: usize, width: usize, inv_sums: &[f32]) {
    for (i, inv) in inv_sums.iter().enumerate() {
        let row = std::slice::from_raw_parts_mut(first.add(i * stride), width);
        row.iter_mut().for_each(|x| *x *= inv);
    }
}

thread_local! {
    /// Per-thread working memory of [`PackedSelfAttentionOp`]: zeroed once when it grows, not
    /// allocated and zeroed for every head (465 KiB of scores for DINOv3's 341 tokens).
    static SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch of at least `len` values (taken, not borrowed, as a
/// rayon worker may start another head inside `f`).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut scratch = SCRATCH.take();
    if scratch.len() < len {
        scratch.resize(len, 0.0);
    }
    let result = f(&mut scratch[..len]);
    SCRATCH.set(scratch);
    result
}

/// Applies rotate-half rotary embeddings to the last `P` tokens of `x` (`[B, H, T, d]`), leaving
/// the first `prefix` tokens untouched. `cos`, `sin`: `[P, d]` with both halves equal.
pub fn rope_suffix(x: &Tensor, prefix: usize, cos: &Tensor, sin: &Tensor) -> CResult<Tensor> {
    let (_, _, t, d) = x.dims4()?;
    let half = d / 2;
    let suffix = x.narrow(2, prefix, t - prefix)?.contiguous()?;
    let (cos, sin) = (cos.narrow(1, 0, half)?, sin.narrow(1, 0, half)?);
    // Candle's fused kernel has no backward pass; the composed form is used for training.
    let rotated = if suffix.track_op() {
        candle_nn::rotary_emb::rope_slow(&suffix, &cos, &sin)?
    } else {
        candle_nn::rotary_emb::rope(&suffix, &cos.contiguous()?, &sin.contiguous()?)?
    };
    if prefix == 0 {
        return Ok(rotated);
    }
    Tensor::cat(&[&x.narrow(2, 0, prefix)?, &rotated], 2)
}

/// Self-attention from a packed q|k|v projection `[B, T, 3*D]`: RoPE (`cos`, `sin`:
/// `[T - prefix, D/H]`, both halves equal) on tokens `prefix..`, softmax(q k^T / sqrt(hd)) v,
/// heads concatenated: `[B, T, D]`.
pub fn packed_self_attention(
    qkv: &Tensor,
    num_heads: usize,
    prefix: usize,
    cos: &Tensor,
    sin: &Tensor,
    compute: Compute,
) -> CResult<Tensor> {
    let (b, t, d3) = qkv.dims3()?;
    let d = d3 / 3;
    let hd = d / num_heads;
    let scale = 1.0 / (hd as f64).sqrt();
    if fast_path(&[qkv, cos, sin]) {
        let op = PackedSelfAttentionOp {
            num_heads,
            prefix,
            scale: scale as f32,
            causal: false,
            compute: products_compute(t, t, hd, compute),
        };
        return qkv.contiguous()?.apply_op3_no_bwd(
            &cos.contiguous()?,
            &sin.contiguous()?,
            &KernelOp(op),
        );
    }
    let heads = qkv
        .reshape((b, t, 3, num_heads, hd))?
        .permute((2, 0, 3, 1, 4))?;
    let q = rope_suffix(&heads.get(0)?.contiguous()?, prefix, cos, sin)?;
    let k = rope_suffix(&heads.get(1)?.contiguous()?, prefix, cos, sin)?;
    let v = heads.get(2)?.contiguous()?;
    attention(&q, &k, &v, scale, false, compute)?
        .transpose(1, 2)?
        .reshape((b, t, d))
}

/// Multi-head self-attention from a packed q|k|v projection `[B, T, 3*D]` (per token
/// `[3, heads, D / heads]`, a `qkv` linear layer's output) without rotary embeddings:
/// softmax(q k^T / sqrt(hd) [+ causal mask]) v, heads side by side, `[B, T, D]`. One task per
/// (batch, head) reads its head where it lies: none of the head split, contiguous copies and
/// merge that the composed form (`None` when the fast path does not apply) costs.
pub fn packed_attention(
    qkv: &Tensor,
    num_heads: usize,
    causal: bool,
    compute: Compute,
) -> CResult<Option<Tensor>> {
    let (_, t, d3) = qkv.dims3()?;
    if !fast_path(&[qkv]) || d3 % (3 * num_heads) != 0 {
        return Ok(None);
    }
    let hd = d3 / 3 / num_heads;
    let no_rope = Tensor::zeros((0, hd), qkv.dtype(), qkv.device())?;
    let op = PackedSelfAttentionOp {
        num_heads,
        prefix: t,
        scale: 1.0 / (hd as f32).sqrt(),
        causal,
        compute: products_compute(t, t, hd, compute),
    };
    qkv.contiguous()?
        .apply_op3_no_bwd(&no_rope, &no_rope, &KernelOp(op))
        .map(Some)
}
