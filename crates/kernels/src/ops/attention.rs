//! Scaled-dot-product attention (plain and causal) and DINOv3's packed self-attention with
//! rotary embeddings on the patch tokens.

use candle_core::{CpuStorage, Shape, Tensor, D};
use rayon::prelude::*;

use crate::simd::with_best_simd;

use super::numerics::softmax_numerators;
use crate::bf16::gemm::BLOCK_WIDTH;
use crate::bf16::{self, StridedMatrix};
use crate::cpu::{fast_path, CResult, F32Inputs, F32Kernel, KernelOp, SendPtr};
use crate::precision::{Compute, Kernel};

use super::narrow_heads::{self, HeadRows, HeadShape};

/// Scaled dot-product attention over `[..., T, d]` queries and `[..., S, d]` keys / values,
/// one task per leading index, each running its own small GEMMs (no cross-thread split of
/// tiny matrices).
struct AttentionOp {
    scale: f32,
    causal: bool,
    products: HeadProducts,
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
        let shape = HeadShape {
            t,
            s,
            width: d,
            scale: self.scale,
            causal: self.causal,
        };
        out.par_chunks_mut(t * dv).enumerate().for_each(|(bi, o)| {
            let rows = |x: &[f32], n: usize, w: usize| HeadRows {
                ptr: x[bi * n * w..].as_ptr(),
                stride: w,
            };
            let qkv = [rows(q, t, d), rows(k, s, d), rows(v, s, dv)];
            // SAFETY: the three are this batch's contiguous rows; `o` is its t x dv block.
            unsafe { attend_head(self.products, shape, qkv, dv, (o.as_mut_ptr(), dv)) };
        });
        let mut out_dims = qd.to_vec();
        out_dims[r - 1] = dv;
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}

/// One head, `out` rows (`out_stride` apart) = softmax(q k^T * scale [+ mask]) v for values
/// `dv` wide, on the products' path (the narrow-head kernel only where v is as wide as q).
///
/// # Safety
/// `q` holds `shape.t` rows, `k` and `v` `shape.s` rows (of `width`, `width` and `dv` f32);
/// `out` `t` rows of `dv` writable, touched by no one else meanwhile; the narrow path only when
/// [`narrow_heads::available`].
unsafe fn attend_head(
    products: HeadProducts,
    shape: HeadShape,
    [q, k, v]: [HeadRows; 3],
    dv: usize,
    (out, out_stride): (*mut f32, usize),
) {
    let (t, s, d) = (shape.t, shape.s, shape.width);
    let compute = match products {
        HeadProducts::NarrowBf16 if dv == d => {
            return with_scratch(&NARROW_SCRATCH, shape.scratch_len(), |scratch| {
                narrow_heads::attend_head(shape, [q, k, v], out, out_stride, scratch)
            });
        }
        HeadProducts::NarrowBf16 => Compute::F32,
        HeadProducts::Gemm(compute) => compute,
    };
    with_scratch(&SCRATCH, t * s + t, |scratch| {
        let (scores, inv_sums) = scratch.split_at_mut(t * s);
        bf16::matmul(
            compute,
            t,
            s,
            d,
            StridedMatrix::new(scores.as_mut_ptr(), 1, s as isize),
            false,
            StridedMatrix::new(q.ptr, 1, q.stride as isize),
            StridedMatrix::new(k.ptr, k.stride as isize, 1),
            0.0,
            shape.scale,
            gemm::Parallelism::None,
        );
        let causal = shape.causal;
        with_best_simd!(for (i, row) in scores.chunks_exact_mut(s).enumerate() {
            // Query i sees keys up to i + (s - t) when causal.
            let visible = if causal { (i + 1 + s - t).min(s) } else { s };
            inv_sums[i] = softmax_numerators(row, visible);
        });
        bf16::matmul(
            compute,
            t,
            dv,
            s,
            StridedMatrix::new(out, 1, out_stride as isize),
            false,
            StridedMatrix::new(scores.as_ptr(), 1, s as isize),
            StridedMatrix::new(v.ptr, 1, v.stride as isize),
            0.0,
            1.0,
            gemm::Parallelism::None,
        );
        normalise_rows(out, out_stride, dv, inv_sums);
    })
}

/// How one head's two products (`q k^T`, `p v`) run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum HeadProducts {
    /// Through [`bf16::matmul`] at this precision.
    Gemm(Compute),
    /// The AVX512-BF16 kernel for head widths the GEMM's blocks do not divide
    /// ([`narrow_heads`]).
    NarrowBf16,
}

/// How an attention's products run for `t` queries and `s` keys of `head_dim` values: f32
/// below 16 queries or keys (temporal attention over a few frames), where a 32 x 32 bf16 block
/// would be under half full and packing costs more than f32 multiplies; the GEMM at `compute`
/// for a head width its 32-wide blocks divide; else, under AVX512-BF16, the narrow-head
/// kernel, since the GEMM would pad the width to whole blocks (the trajectory DiT's heads of
/// 42, padded to 64, ran slower in bf16 than in f32: `dit_ops_bench`, Zen 5, 1.39 ms against
/// 1.27 per block), and f32 on the other kernels.
pub(super) fn head_products(t: usize, s: usize, head_dim: usize, compute: Compute) -> HeadProducts {
    if t < 16 || s < 16 {
        HeadProducts::Gemm(Compute::F32)
    } else if head_dim.is_multiple_of(BLOCK_WIDTH) {
        HeadProducts::Gemm(compute)
    } else if compute.unquantized() == Compute::Bf16(Kernel::Avx512Bf16)
        && narrow_heads::available()
    {
        HeadProducts::NarrowBf16
    } else {
        HeadProducts::Gemm(Compute::F32)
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
        let products = head_products(t, s, q.dim(D::Minus1)?, compute);
        q.contiguous()?.apply_op3_no_bwd(
            &k.contiguous()?,
            &v.contiguous()?,
            &KernelOp(AttentionOp {
                scale: scale as f32,
                causal,
                products,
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
    products: HeadProducts,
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
        let shape = HeadShape {
            t,
            s: t,
            width: hd,
            scale: self.scale,
            causal: self.causal,
        };
        (0..b * h).into_par_iter().for_each(|task| {
            let (bi, hi) = (task / h, task % h);
            let head = |part: usize| HeadRows {
                ptr: qkv[bi * t * d3 + part * d + hi * hd..].as_ptr(),
                stride: d3,
            };
            let dst = (
                // SAFETY: this task alone writes the [t, hd] block of `out` at rows of batch
                // bi, columns of head hi.
                unsafe { { out_ptr }.0.add(bi * t * d + hi * hd) },
                d,
            );
            if self.prefix >= t {
                // SAFETY: q, k and v are read in place, rows 3D apart.
                unsafe { attend_head(self.products, shape, [head(0), head(1), head(2)], hd, dst) };
                return;
            }
            with_scratch(&ROTATED, 2 * t * hd, |rotated| {
                let (q, k) = rotated.split_at_mut(t * hd);
                for r in 0..t {
                    let row = bi * t * d3 + r * d3 + hi * hd;
                    q[r * hd..(r + 1) * hd].copy_from_slice(&qkv[row..row + hd]);
                    k[r * hd..(r + 1) * hd].copy_from_slice(&qkv[row + d..row + d + hd]);
                }
                self.rope(q, hd, cos, sin);
                self.rope(k, hd, cos, sin);
                let rows = |x: &[f32]| HeadRows {
                    ptr: x.as_ptr(),
                    stride: hd,
                };
                // SAFETY: the rotated q, k are [t, hd]; v is read in place as above.
                unsafe { attend_head(self.products, shape, [rows(q), rows(k), head(2)], hd, dst) };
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
    /// Per-thread working memory of one head's scores (f32 products): zeroed once when it
    /// grows, not allocated and zeroed for every head (465 KiB of scores for DINOv3's 341
    /// tokens).
    static SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
    /// The same for the rotated q and k of [`PackedSelfAttentionOp`].
    static ROTATED: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
    /// The same for the narrow-head kernel's packed operands.
    static NARROW_SCRATCH: std::cell::Cell<Vec<u32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// Runs `f` on this thread's `cell` of at least `len` values (taken, not borrowed, as a
/// rayon worker may start another head inside `f`).
fn with_scratch<T: Copy + Default, R>(
    cell: &'static std::thread::LocalKey<std::cell::Cell<Vec<T>>>,
    len: usize,
    f: impl FnOnce(&mut [T]) -> R,
) -> R {
    let mut scratch = cell.take();
    if scratch.len() < len {
        scratch.resize(len, T::default());
    }
    let result = f(&mut scratch[..len]);
    cell.set(scratch);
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
            products: head_products(t, t, hd, compute),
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
        products: head_products(t, t, hd, compute),
    };
    qkv.contiguous()?
        .apply_op3_no_bwd(&no_rope, &no_rope, &KernelOp(op))
        .map(Some)
}
