//! Fast CPU kernels for the operations where Candle's generic CPU path is slow: fused
//! linear + bias, GELU / SiLU, LayerNorm and scaled-dot-product attention.
//!
//! Each public function takes the fast path for contiguous f32 tensors on the CPU that do not
//! need gradients, and otherwise composes ordinary Candle operations (GPU, other dtypes,
//! training), which also serve as the reference the fast paths are tested against.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor, D};
use rayon::prelude::*;

mod expand;
mod sana_attention;
pub use expand::expand;
pub use sana_attention::{sana_attention, sana_attention_reference};

/// A raw output pointer handed to parallel tasks, each of which writes a disjoint part of one
/// live buffer.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: only used for tasks that write disjoint index sets of one live buffer.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// A method call, so that closures capture the whole (Send) wrapper, not its field.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}
use crate::bf16::{self, Compute, PackedB, PackedCache};

type CResult<T> = candle_core::Result<T>;

/// Whether the fast CPU kernels apply: every tensor on the CPU, f32, and not tracked for
/// gradients (the kernels have no backward pass).
pub(crate) fn fast_path(tensors: &[&Tensor]) -> bool {
    tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op())
}

/// The f32 elements of a contiguous CPU storage, or an error naming `what`.
pub(crate) fn f32_slice<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> CResult<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

/// Runs `body` compiled for AVX-512 when the CPU has it (Candle's own build targets baseline
/// x86-64), so that plain loops over f32 slices vectorise 16 wide.
macro_rules! with_best_simd {
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma")]
            unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports the enabled features (checked just above).
                unsafe { avx512(|| $body) }
            } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            {
                // SAFETY: as above.
                unsafe { avx2(|| $body) }
            } else {
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}

// After `with_best_simd`, which its kernels use.
pub mod fused;

/// Elements per parallel work item for elementwise kernels.
const CHUNK: usize = 16 * 1024;

/// exp(x) for f32, branch-free so that loops over it vectorise; relative error below 2 ulp
/// over the range where the result is a normal number.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    let n = (x * std::f32::consts::LOG2_E).round();
    // Cody-Waite reduction: r = x - n ln2, with ln2 split in two for precision.
    let r = n.mul_add(-0.693_145_75, x);
    let r = n.mul_add(-1.428_606_8e-6, r);
    // Minimax polynomial for exp on [-ln2/2, ln2/2].
    let mut p = 1.987_569_1e-4f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let p = (p * r).mul_add(r, r) + 1.0;
    // n as an integer through the float's mantissa (exact for |n| < 2^22): `n as i32`
    // saturates, which LLVM only emits lane by lane, and it kept softmax and GELU scalar.
    let n_int = (n + 12_582_912.0).to_bits() as i32 - 0x4b40_0000;
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    p * scale
}

/// erf(x) as PyTorch's vectorised CPU kernel computes it (Abramowitz & Stegun 7.1.26), so
/// GELU matches its numbers closely.
#[inline(always)]
fn erf_as_torch(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / 0.327_591_1f32.mul_add(a, 1.0);
    let mut r = 1.061_405_4f32.mul_add(t, -1.453_152);
    r = r.mul_add(t, 1.421_413_8);
    r = r.mul_add(t, -0.284_496_74);
    r = r.mul_add(t, 0.254_829_6);
    let y = (-(t * fast_exp(-a * a))).mul_add(r, 1.0);
    y.copysign(x)
}

#[inline(always)]
fn gelu_erf_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_as_torch(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
fn gelu_tanh_scalar(x: f32) -> f32 {
    // tanh(u) = 1 - 2 / (exp(2u) + 1)
    let u = 0.797_884_6 * (x + 0.044_715 * x * x * x);
    let tanh = 1.0 - 2.0 / (fast_exp(2.0 * u) + 1.0);
    0.5 * x * (1.0 + tanh)
}

#[inline(always)]
fn silu_scalar(x: f32) -> f32 {
    x / (1.0 + fast_exp(-x))
}

/// d/dx of [`gelu_tanh_scalar`].
#[inline(always)]
fn gelu_tanh_derivative(x: f32) -> f32 {
    let u = 0.797_884_6 * (x + 0.044_715 * x * x * x);
    let tanh = 1.0 - 2.0 / (fast_exp(2.0 * u) + 1.0);
    let du = 0.797_884_6 * (1.0 + 3.0 * 0.044_715 * x * x);
    0.5 * (1.0 + tanh) + 0.5 * x * (1.0 - tanh * tanh) * du
}

/// d/dx of [`silu_scalar`]: s (1 + x (1 - s)) with s = sigmoid(x).
#[inline(always)]
fn silu_derivative(x: f32) -> f32 {
    let s = 1.0 / (1.0 + fast_exp(-x));
    s * (1.0 + x * (1.0 - s))
}

/// Elementwise activations with fast CPU kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unary {
    GeluErf,
    GeluTanh,
    Silu,
    Relu,
}

impl Unary {
    fn apply_slice(self, src: &[f32], dst: &mut [f32]) {
        with_best_simd!(match self {
            Unary::GeluErf => src
                .iter()
                .zip(dst.iter_mut())
                .for_each(|(s, d)| *d = gelu_erf_scalar(*s)),
            Unary::GeluTanh => src
                .iter()
                .zip(dst.iter_mut())
                .for_each(|(s, d)| *d = gelu_tanh_scalar(*s)),
            Unary::Silu => src
                .iter()
                .zip(dst.iter_mut())
                .for_each(|(s, d)| *d = silu_scalar(*s)),
            Unary::Relu => src
                .iter()
                .zip(dst.iter_mut())
                .for_each(|(s, d)| *d = s.max(0.0)),
        })
    }

    /// The same function composed from Candle operations.
    fn reference(self, x: &Tensor) -> CResult<Tensor> {
        match self {
            Unary::GeluErf => x.gelu_erf(),
            Unary::GeluTanh => x.gelu(),
            Unary::Silu => x.silu(),
            Unary::Relu => x.relu(),
        }
    }

    /// Whether the kernel has a backward pass ([`UnaryGrad`]).
    fn has_derivative(self) -> bool {
        matches!(self, Unary::GeluTanh | Unary::Silu)
    }

    /// `d = g * f'(x)` elementwise.
    fn derivative_slice(self, x: &[f32], g: &[f32], d: &mut [f32]) {
        let items = d.iter_mut().zip(x).zip(g);
        with_best_simd!(match self {
            Unary::GeluTanh => items.for_each(|((d, x), g)| *d = g * gelu_tanh_derivative(*x)),
            Unary::Silu => items.for_each(|((d, x), g)| *d = g * silu_derivative(*x)),
            Unary::GeluErf | Unary::Relu => unreachable!("checked by has_derivative"),
        })
    }

    pub fn forward(self, x: &Tensor) -> CResult<Tensor> {
        if fast_path(&[x]) {
            x.contiguous()?.apply_op1_no_bwd(&self)
        } else if x.device().is_cpu() && x.dtype() == DType::F32 && self.has_derivative() {
            // Training: the fast kernel with its own backward pass (Candle's composed GELU
            // spent 28 % of a DiT training step in libm's expm1 / pow / tanh).
            x.contiguous()?.apply_op1(self)
        } else {
            self.reference(x)
        }
    }
}

/// `grad * f'(x)` for an activation `f`: the backward pass of [`Unary`].
struct UnaryGrad(Unary);

impl CustomOp2 for UnaryGrad {
    fn name(&self) -> &'static str {
        "unidwm-unary-grad"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        x_layout: &Layout,
        gs: &CpuStorage,
        g_layout: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(xs, x_layout, "activation input")?;
        let g = f32_slice(gs, g_layout, "activation gradient")?;
        if x.len() != g.len() {
            candle_core::bail!("activation gradient: {} vs {} elements", g.len(), x.len());
        }
        let mut dst = vec![0f32; x.len()];
        dst.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK).zip(g.par_chunks(CHUNK)))
            .for_each(|(d, (x, g))| self.0.derivative_slice(x, g, d));
        Ok((CpuStorage::F32(dst), x_layout.shape().clone()))
    }
}

impl CustomOp1 for Unary {
    fn name(&self) -> &'static str {
        "unidwm-unary"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let src = f32_slice(storage, layout, "activation input")?;
        let mut dst = vec![0f32; src.len()];
        src.par_chunks(CHUNK)
            .zip(dst.par_chunks_mut(CHUNK))
            .for_each(|(s, d)| self.apply_slice(s, d));
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> CResult<Option<Tensor>> {
        if !self.has_derivative() {
            candle_core::bail!("{self:?} has no backward pass");
        }
        let grad = arg
            .contiguous()?
            .apply_op2_no_bwd(&grad_res.contiguous()?, &UnaryGrad(*self))?;
        Ok(Some(grad))
    }
}

/// LayerNorm over the last dimension with a two-pass (centred) variance, as PyTorch computes
/// it; Candle's CPU kernel uses E[x^2] - E[x]^2, which loses precision on large activations.
struct LayerNormOp {
    eps: f32,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "unidwm-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "layer norm input")?;
        let weight = f32_slice(s2, l2, "layer norm weight")?;
        let bias = f32_slice(s3, l3, "layer norm bias")?;
        let dim = weight.len();
        let eps = self.eps;
        let mut dst = vec![0f32; x.len()];
        let rows_per_task = (CHUNK / dim).max(1);
        x.par_chunks(rows_per_task * dim)
            .zip(dst.par_chunks_mut(rows_per_task * dim))
            .for_each(|(xs, ds)| {
                with_best_simd!(
                    for (row, out) in xs.chunks_exact(dim).zip(ds.chunks_exact_mut(dim)) {
                        let (mean, inv_std) = row_stats(row, eps);
                        for (((o, v), w), b) in out.iter_mut().zip(row).zip(weight).zip(bias) {
                            *o = ((v - mean) * inv_std).mul_add(*w, *b);
                        }
                    }
                )
            });
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }
}

/// Mean and `1 / sqrt(var + eps)` of one row, the variance two-pass (centred).
#[inline(always)]
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum(row) / n;
    let mut var_lanes = [0f32; 16];
    for chunk in row.chunks(16) {
        for (l, v) in var_lanes.iter_mut().zip(chunk) {
            let c = v - mean;
            *l = c.mul_add(c, *l);
        }
    }
    let var = var_lanes.iter().sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Sum in 16 independent lanes (vectorises, and is closer to PyTorch's pairwise-style sums
/// than a single running total).
#[inline(always)]
fn lane_sum(xs: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    for chunk in xs.chunks(16) {
        for (l, v) in lanes.iter_mut().zip(chunk) {
            *l += v;
        }
    }
    lanes.iter().sum()
}

/// Maximum in 16 independent lanes (a single running max does not vectorise); the same value
/// as a sequential fold.
#[inline(always)]
fn lane_max(xs: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 16];
    for chunk in xs.chunks(16) {
        for (l, v) in lanes.iter_mut().zip(chunk) {
            *l = l.max(*v);
        }
    }
    lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

/// LayerNorm over the last dimension.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> CResult<Tensor> {
    if fast_path(&[x, weight, bias]) {
        x.contiguous()?
            .apply_op3_no_bwd(weight, bias, &LayerNormOp { eps: eps as f32 })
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

/// `y = x W^T + b` as one GEMM that accumulates onto the bias (no separate broadcast pass).
/// Under bf16 the GEMM reads the weight packed once in `cache` (or packed per call without one).
struct LinearOp {
    compute: Compute,
    cache: Option<PackedCache>,
}

impl LinearOp {
    fn new(cache: Option<&PackedCache>) -> Self {
        Self {
            compute: bf16::global(),
            cache: cache.cloned(),
        }
    }
}

/// What a linear layer's GEMM accumulates onto.
#[derive(Clone, Copy)]
enum Accumulate<'a> {
    Nothing,
    Bias(&'a [f32]),
    /// A residual stream (same shape as the output), plus the bias if any.
    Residual(&'a [f32], Option<&'a [f32]>),
}

fn linear_cpu(
    op: &LinearOp,
    x: &[f32],
    xl: &Layout,
    w: &[f32],
    onto: Accumulate,
    out_features: usize,
) -> CResult<(CpuStorage, Shape)> {
    let dims = xl.shape().dims();
    let in_features = *dims.last().unwrap_or(&0);
    let rows = xl.shape().elem_count() / in_features.max(1);
    let mut dst = vec![0f32; rows * out_features];
    let rows_per_task = (CHUNK / out_features.max(1)).max(1);
    match onto {
        Accumulate::Nothing => {}
        Accumulate::Bias(b) => dst
            .par_chunks_mut(out_features)
            .for_each(|row| row.copy_from_slice(b)),
        Accumulate::Residual(r, bias) => dst
            .par_chunks_mut(rows_per_task * out_features)
            .zip(r.par_chunks(rows_per_task * out_features))
            .for_each(|(d, r)| match bias {
                Some(b) => with_best_simd!(for (drow, rrow) in d
                    .chunks_exact_mut(out_features)
                    .zip(r.chunks_exact(out_features))
                {
                    for ((o, rv), bv) in drow.iter_mut().zip(rrow).zip(b) {
                        *o = rv + bv;
                    }
                }),
                None => d.copy_from_slice(r),
            }),
    }
    let read_dst = !matches!(onto, Accumulate::Nothing);
    match (rows > 0 && out_features > 0, op.compute) {
        (false, _) => {}
        (true, Compute::Bf16(kernel)) => {
            let pack = || vec![PackedB::from_linear_weight(w, out_features, in_features)];
            let per_call;
            let packed = match &op.cache {
                Some(cache) => &cache.get_or_pack(pack)[0],
                None => {
                    per_call = pack();
                    &per_call[0]
                }
            };
            // SAFETY: x is `rows x in` row-major and dst `rows x out`, matching the strides.
            unsafe {
                bf16::gemm::matmul_packed(
                    kernel,
                    rows,
                    out_features,
                    dst.as_mut_ptr(),
                    1,
                    out_features as isize,
                    read_dst,
                    x.as_ptr(),
                    1,
                    in_features as isize,
                    packed,
                    1.0,
                    1.0,
                    true,
                );
            }
        }
        (true, Compute::F32) => {
            // `gemm` takes dot-product paths for tiny problems (one row, or rows x out <=
            // 256), which sum in another order than its main kernel. Padding the rows keeps
            // every call on the main kernel, so a row's result does not depend on how many
            // rows are batched with it (the server batches requests).
            let padded_rows = rows.max(2).max(256 / out_features + 1);
            if padded_rows > rows {
                let mut x_padded = vec![0f32; padded_rows * in_features];
                x_padded[..x.len()].copy_from_slice(x);
                let mut dst_padded = vec![0f32; padded_rows * out_features];
                dst_padded[..dst.len()].copy_from_slice(&dst);
                f32_linear_gemm(
                    (padded_rows, in_features, out_features),
                    &x_padded,
                    w,
                    &mut dst_padded,
                    read_dst,
                );
                let used = dst.len();
                dst.copy_from_slice(&dst_padded[..used]);
            } else {
                f32_linear_gemm((rows, in_features, out_features), x, w, &mut dst, read_dst);
            }
        }
    }
    let mut out_dims = dims.to_vec();
    *out_dims
        .last_mut()
        .expect("linear input has a last dimension") = out_features;
    Ok((CpuStorage::F32(dst), Shape::from_dims(&out_dims)))
}

/// `dst (+)= x W^T` in f32 with `gemm`: `x` is `rows x in`, `w` is `[out, in]` and `dst` is
/// `rows x out`, all contiguous row-major.
fn f32_linear_gemm(
    (rows, in_features, out_features): (usize, usize, usize),
    x: &[f32],
    w: &[f32],
    dst: &mut [f32],
    read_dst: bool,
) {
    assert!(
        x.len() >= rows * in_features
            && w.len() >= out_features * in_features
            && dst.len() >= rows * out_features,
        "linear buffers smaller than their shapes"
    );
    // SAFETY: the asserted sizes make the pointers cover `rows x in`, `out x in` and
    // `rows x out` contiguous row-major buffers, matching the strides passed.
    unsafe {
        gemm::gemm(
            rows,
            out_features,
            in_features,
            dst.as_mut_ptr(),
            1,
            out_features as isize,
            read_dst,
            x.as_ptr(),
            1,
            in_features as isize,
            // W is [out, in] row-major, so W^T has column stride `in` and row stride 1.
            w.as_ptr(),
            in_features as isize,
            1,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm_parallelism(),
        );
    }
}

pub fn gemm_parallelism() -> gemm::Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => gemm::Parallelism::None,
        n => gemm::Parallelism::Rayon(n),
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "unidwm-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "linear input")?;
        let w = f32_slice(s2, l2, "linear weight")?;
        linear_cpu(self, x, l1, w, Accumulate::Nothing, l2.dims()[0])
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = linear_backward(x, w, grad, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

/// Gradients of `y = x W^T (+ b)` from `dy`: `dx = dy W`, `dW = dy^T x` and, with `bias`,
/// `db` the column sums of `dy`.
fn linear_backward(
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
    bias: bool,
) -> CResult<(Tensor, Tensor, Option<Tensor>)> {
    let (out_features, in_features) = w.dims2()?;
    let rows = x.elem_count() / in_features.max(1);
    // Detached: the gradients are plain tensors, not part of the graph.
    let dy = grad.detach().contiguous()?.reshape((rows, out_features))?;
    let x2 = x.detach().reshape((rows, in_features))?;
    let dx = dy.matmul(&w.detach())?.reshape(x.shape())?;
    let dw = dy.t()?.matmul(&x2)?;
    let db = if bias {
        Some(expand::column_sums(&dy)?)
    } else {
        None
    };
    Ok((dx, dw, db))
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "unidwm-linear-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "linear input")?;
        let w = f32_slice(s2, l2, "linear weight")?;
        let b = f32_slice(s3, l3, "linear bias")?;
        linear_cpu(self, x, l1, w, Accumulate::Bias(b), l2.dims()[0])
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = linear_backward(x, w, grad, true)?;
        Ok((Some(dx), Some(dw), db))
    }
}

/// `x W^T + b` for `x` of any rank; `weight` is `[out, in]`.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> CResult<Tensor> {
    linear_cached(x, weight, bias, None)
}

/// [`linear`], with the weight's bf16 packing kept in `cache` (see [`PackedCache`]).
pub fn linear_cached(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    cache: Option<&PackedCache>,
) -> CResult<Tensor> {
    let mut all = vec![x, weight];
    all.extend(bias);
    if fast_path(&all) {
        let x = x.contiguous()?;
        let weight = weight.contiguous()?;
        let op = LinearOp::new(cache);
        match bias {
            Some(b) => x.apply_op3_no_bwd(&weight, &b.contiguous()?, &op),
            None => x.apply_op2_no_bwd(&weight, &op),
        }
    } else if fused::applies(&all) && x.rank() >= 1 {
        // Training on the CPU: the same kernel, with a backward pass (one node, no bias
        // broadcast or reshapes in the graph).
        let x = x.contiguous()?;
        let weight = weight.contiguous()?;
        let op = LinearOp::new(cache);
        match bias {
            Some(b) => x.apply_op3(&weight, &b.contiguous()?, op),
            None => x.apply_op2(&weight, op),
        }
    } else {
        let dims = x.dims().to_vec();
        let in_features = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / in_features.max(1);
        let y = x.reshape((rows, in_features))?.matmul(&weight.t()?)?;
        let y = match bias {
            Some(b) => (&y + expand(b, y.shape())?)?,
            None => y,
        };
        let mut out_dims = dims;
        *out_dims.last_mut().expect("rank >= 1") = weight.dim(0)?;
        y.reshape(out_dims)
    }
}

/// `residual + x W^T + b` in one GEMM pass (the residual stream is the GEMM's accumulator).
struct LinearResidualOp {
    bias: Option<Vec<f32>>,
    linear: LinearOp,
}

impl CustomOp3 for LinearResidualOp {
    fn name(&self) -> &'static str {
        "unidwm-linear-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "linear input")?;
        let w = f32_slice(s2, l2, "linear weight")?;
        let r = f32_slice(s3, l3, "residual")?;
        let onto = Accumulate::Residual(r, self.bias.as_deref());
        linear_cpu(&self.linear, x, l1, w, onto, l2.dims()[0])
    }
}

/// `residual + x W^T + b`; `residual` has the output's shape.
pub fn linear_residual(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    residual: &Tensor,
) -> CResult<Tensor> {
    linear_residual_cached(x, weight, bias, residual, None)
}

/// [`linear_residual`], with the weight's bf16 packing kept in `cache`.
pub fn linear_residual_cached(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    residual: &Tensor,
    cache: Option<&PackedCache>,
) -> CResult<Tensor> {
    let mut all = vec![x, weight, residual];
    all.extend(bias);
    if fast_path(&all) {
        let op = LinearResidualOp {
            bias: bias.map(|b| b.to_vec1::<f32>()).transpose()?,
            linear: LinearOp::new(cache),
        };
        let y = x.contiguous()?.apply_op3_no_bwd(
            &weight.contiguous()?,
            &residual.contiguous()?,
            &op,
        )?;
        if y.dims() != residual.dims() {
            candle_core::bail!(
                "linear_residual: output {:?} does not match residual {:?}",
                y.dims(),
                residual.dims()
            );
        }
        Ok(y)
    } else {
        residual + linear(x, weight, bias)?
    }
}

/// Scaled dot-product attention over `[..., T, d]` queries and `[..., S, d]` keys / values,
/// one task per leading index, each running its own small GEMMs (no cross-thread split of
/// tiny matrices).
struct AttentionOp {
    scale: f32,
    causal: bool,
    compute: Compute,
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "unidwm-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let q = f32_slice(s1, l1, "attention queries")?;
        let k = f32_slice(s2, l2, "attention keys")?;
        let v = f32_slice(s3, l3, "attention values")?;
        let qd = l1.dims();
        let r = qd.len();
        let (t, d) = (qd[r - 2], qd[r - 1]);
        let s = l2.dims()[r - 2];
        let dv = l3.dims()[r - 1];
        let batch = q.len() / (t * d).max(1);
        let mut out = vec![0f32; batch * t * dv];
        let (scale, causal) = (self.scale, self.causal);
        out.par_chunks_mut(t * dv).enumerate().for_each_init(
            || vec![0f32; t * s],
            |scores, (bi, o)| {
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
                        scores.as_mut_ptr(),
                        1,
                        s as isize,
                        false,
                        qb.as_ptr(),
                        1,
                        d as isize,
                        kb.as_ptr(),
                        d as isize,
                        1,
                        0.0,
                        scale,
                        gemm::Parallelism::None,
                    );
                }
                with_best_simd!(for (i, row) in scores.chunks_exact_mut(s).enumerate() {
                    // Query i sees keys up to i + (s - t) when causal.
                    let visible = if causal { (i + 1 + s - t).min(s) } else { s };
                    let (kept, masked) = row.split_at_mut(visible);
                    masked.iter_mut().for_each(|x| *x = 0.0);
                    let max = lane_max(kept);
                    kept.iter_mut().for_each(|x| *x = fast_exp(*x - max));
                    let inv = 1.0 / lane_sum(kept);
                    kept.iter_mut().for_each(|x| *x *= inv);
                });
                // SAFETY: as above.
                unsafe {
                    bf16::matmul(
                        self.compute,
                        t,
                        dv,
                        s,
                        o.as_mut_ptr(),
                        1,
                        dv as isize,
                        false,
                        scores.as_ptr(),
                        1,
                        s as isize,
                        vb.as_ptr(),
                        1,
                        dv as isize,
                        0.0,
                        1.0,
                        gemm::Parallelism::None,
                    );
                }
            },
        );
        let mut out_dims = qd.to_vec();
        out_dims[r - 1] = dv;
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}

/// softmax(q k^T * scale [+ causal mask]) v. `causal` lets query i see keys `..= i + S - T`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, causal: bool) -> CResult<Tensor> {
    if q.rank() < 2 || q.rank() != k.rank() || q.rank() != v.rank() {
        candle_core::bail!("attention: q, k, v must have the same rank >= 2");
    }
    if fast_path(&[q, k, v]) {
        // Fewer than 16 queries or keys (temporal attention over a few frames) would fill
        // under half of a 32 x 32 bf16 block: packing costs more than f32 multiplies.
        let (t, s) = (q.dim(D::Minus2)?, k.dim(D::Minus2)?);
        let compute = if t < 16 || s < 16 {
            Compute::F32
        } else {
            bf16::global()
        };
        q.contiguous()?.apply_op3_no_bwd(
            &k.contiguous()?,
            &v.contiguous()?,
            &AttentionOp {
                scale: scale as f32,
                causal,
                compute,
            },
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

impl CustomOp2 for RowNorm {
    fn name(&self) -> &'static str {
        "unidwm-row-norm-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "norm input")?;
        let r = f32_slice(s2, l2, "norm residual")?;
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
            x.apply_op2_no_bwd(&r.contiguous()?, &op)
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

/// `value * silu(gate)` where `value` and `gate` are the two halves of the last dimension
/// (`torch.chunk(x, 2, dim)` then a SiLU gate).
struct GluSilu;

impl CustomOp1 for GluSilu {
    fn name(&self) -> &'static str {
        "unidwm-glu-silu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "gated input")?;
        let mut dims = layout.dims().to_vec();
        let two_h = *dims.last().unwrap_or(&0);
        let h = two_h / 2;
        let rows = x.len() / two_h.max(1);
        let mut dst = vec![0f32; rows * h];
        let rows_per_task = (CHUNK / two_h.max(1)).max(1);
        dst.par_chunks_mut(rows_per_task * h)
            .zip(x.par_chunks(rows_per_task * two_h))
            .for_each(|(ds, xs)| {
                with_best_simd!(
                    for (o, row) in ds.chunks_exact_mut(h).zip(xs.chunks_exact(two_h)) {
                        let (value, gate) = row.split_at(h);
                        for ((o, v), g) in o.iter_mut().zip(value).zip(gate) {
                            *o = v * silu_scalar(*g);
                        }
                    }
                )
            });
        *dims.last_mut().expect("rank >= 1") = h;
        Ok((CpuStorage::F32(dst), Shape::from_dims(&dims)))
    }
}

/// `x[..., :h] * silu(x[..., h:])` for a last dimension of `2h`.
pub fn glu_silu(x: &Tensor) -> CResult<Tensor> {
    let two_h = x.dim(D::Minus1)?;
    if two_h % 2 != 0 {
        candle_core::bail!("glu_silu: odd last dimension {two_h}");
    }
    if fast_path(&[x]) {
        x.contiguous()?.apply_op1_no_bwd(&GluSilu)
    } else {
        let h = two_h / 2;
        x.narrow(D::Minus1, 0, h)?
            .mul(&x.narrow(D::Minus1, h, h)?.silu()?)
    }
}

/// Elementwise `a + b` for tensors of the same shape, multi-threaded.
struct AddOp;

impl CustomOp2 for AddOp {
    fn name(&self) -> &'static str {
        "unidwm-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let a = f32_slice(s1, l1, "add lhs")?;
        let b = f32_slice(s2, l2, "add rhs")?;
        let mut dst = vec![0f32; a.len()];
        dst.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(d, (a, b))| {
                d.iter_mut()
                    .zip(a.iter().zip(b))
                    .for_each(|(d, (a, b))| *d = a + b)
            });
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }
}

/// `a + b` (same shapes).
pub fn add(a: &Tensor, b: &Tensor) -> CResult<Tensor> {
    if a.dims() != b.dims() {
        candle_core::bail!("add: shapes {:?} and {:?} differ", a.dims(), b.dims());
    }
    if fast_path(&[a, b]) {
        a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &AddOp)
    } else {
        a + b
    }
}

/// Multi-head self-attention straight from a packed `[B, T, 3*D]` q|k|v projection, with
/// rotate-half rotary embeddings on all tokens from `prefix` on, writing `[B, T, D]` with heads
/// side by side. One fused pass per (batch, head): no head split, RoPE or transpose copies.
struct PackedSelfAttentionOp {
    num_heads: usize,
    prefix: usize,
    scale: f32,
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

impl CustomOp3 for PackedSelfAttentionOp {
    fn name(&self) -> &'static str {
        "unidwm-packed-self-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let qkv = f32_slice(s1, l1, "packed qkv")?;
        let cos = f32_slice(s2, l2, "rope cos")?;
        let sin = f32_slice(s3, l3, "rope sin")?;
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
        let mut out = vec![0f32; b * t * d];
        let out_ptr = SendPtr(out.as_mut_ptr());
        (0..b * h).into_par_iter().for_each_init(
            || (vec![0f32; t * hd], vec![0f32; t * hd], vec![0f32; t * t]),
            |(q, k, scores), task| {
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
                        scores.as_mut_ptr(),
                        1,
                        t as isize,
                        false,
                        q.as_ptr(),
                        1,
                        hd as isize,
                        k.as_ptr(),
                        hd as isize,
                        1,
                        0.0,
                        self.scale,
                        gemm::Parallelism::None,
                    );
                }
                with_best_simd!(for row in scores.chunks_exact_mut(t) {
                    let max = lane_max(row);
                    row.iter_mut().for_each(|x| *x = fast_exp(*x - max));
                    let inv = 1.0 / lane_sum(row);
                    row.iter_mut().for_each(|x| *x *= inv);
                });
                // SAFETY: v is read in place with row stride 3D; this task alone writes the
                // [t, hd] block of `out` at rows of batch bi, columns of head hi.
                unsafe {
                    let v = qkv.as_ptr().add(base + 2 * d + hi * hd);
                    let dst = { out_ptr }.0.add(bi * t * d + hi * hd);
                    bf16::matmul(
                        self.compute,
                        t,
                        hd,
                        t,
                        dst,
                        1,
                        d as isize,
                        false,
                        scores.as_ptr(),
                        1,
                        t as isize,
                        v,
                        1,
                        d3 as isize,
                        0.0,
                        1.0,
                        gemm::Parallelism::None,
                    );
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from_dims(&[b, t, d])))
    }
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
            compute: bf16::global(),
        };
        return qkv
            .contiguous()?
            .apply_op3_no_bwd(&cos.contiguous()?, &sin.contiguous()?, &op);
    }
    let heads = qkv
        .reshape((b, t, 3, num_heads, hd))?
        .permute((2, 0, 3, 1, 4))?;
    let q = rope_suffix(&heads.get(0)?.contiguous()?, prefix, cos, sin)?;
    let k = rope_suffix(&heads.get(1)?.contiguous()?, prefix, cos, sin)?;
    let v = heads.get(2)?.contiguous()?;
    attention(&q, &k, &v, scale, false)?
        .transpose(1, 2)?
        .reshape((b, t, d))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{max_abs_diff, uniform};

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        uniform(shape, seed, 3.0)
    }

    #[test]
    fn exp_matches_std() {
        for i in -8700..8800i32 {
            let x = i as f32 * 0.01;
            let (a, b) = (fast_exp(x), x.exp());
            assert!(((a - b) / b).abs() < 3e-7, "exp({x}) = {a}, expected {b}");
        }
    }

    #[test]
    fn activations_match_candle() {
        let x = randn(&[3, 1000], 1);
        for op in [Unary::GeluErf, Unary::GeluTanh, Unary::Silu, Unary::Relu] {
            let fast = op.forward(&x).unwrap();
            let reference = op.reference(&x).unwrap();
            assert!(max_abs_diff(&fast, &reference) < 2e-6, "{op:?}");
        }
    }

    #[test]
    fn activation_gradients_match_candle() {
        let x = randn(&[3, 1000], 8);
        let weights = randn(&[3, 1000], 9);
        for op in [Unary::GeluTanh, Unary::Silu] {
            let grad_of = |f: &dyn Fn(&Tensor) -> CResult<Tensor>| {
                let var = candle_core::Var::from_tensor(&x).unwrap();
                let loss = f(var.as_tensor())
                    .unwrap()
                    .mul(&weights)
                    .unwrap()
                    .sum_all()
                    .unwrap();
                loss.backward()
                    .unwrap()
                    .get(var.as_tensor())
                    .unwrap()
                    .clone()
            };
            let fast = grad_of(&|t| op.forward(t));
            let reference = grad_of(&|t| op.reference(t));
            assert!(max_abs_diff(&fast, &reference) < 1e-5, "{op:?}");
        }
    }

    #[test]
    fn layer_norm_matches_composition() {
        let x = (randn(&[7, 96], 2) + 50.0).unwrap();
        let w = randn(&[96], 3);
        let b = randn(&[96], 4);
        let fast = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let x64 = x.to_dtype(DType::F64).unwrap();
        let mean = x64.mean_keepdim(D::Minus1).unwrap();
        let c = x64.broadcast_sub(&mean).unwrap();
        let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let reference = c
            .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(&w.to_dtype(DType::F64).unwrap())
            .unwrap()
            .broadcast_add(&b.to_dtype(DType::F64).unwrap())
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-4);
    }

    /// A row's result is the same bits however many rows share the call: the server batches
    /// requests and promises the serial answers. Shapes cover gemm's one-row and tiny paths.
    #[test]
    fn linear_rows_do_not_depend_on_the_batch() {
        for (rows, others, inp, out) in [
            (1, 2, 64, 128),
            (8, 16, 128, 3),
            (1, 1, 4, 128),
            (3, 60, 33, 17),
        ] {
            let x = randn(&[rows, inp], 11);
            let more = Tensor::cat(&[&x, &randn(&[others, inp], 12)], 0).unwrap();
            let w = randn(&[out, inp], 13);
            let b = randn(&[out], 14);
            let alone = linear(&x, &w, Some(&b)).unwrap();
            let batched = linear(&more, &w, Some(&b))
                .unwrap()
                .narrow(0, 0, rows)
                .unwrap();
            let bits = |t: &Tensor| -> Vec<u32> {
                t.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect()
            };
            assert_eq!(
                bits(&alone),
                bits(&batched),
                "{rows}+{others} rows, {inp} -> {out}"
            );
        }
    }

    #[test]
    fn linear_matches_matmul() {
        let x = randn(&[2, 5, 33], 5);
        let w = randn(&[17, 33], 6);
        let b = randn(&[17], 7);
        let fast = linear(&x, &w, Some(&b)).unwrap();
        let reference = x
            .broadcast_matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-4);
        let fast = linear(&x, &w, None).unwrap();
        let reference = x.broadcast_matmul(&w.t().unwrap()).unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-4);
    }

    /// The training path's own backward pass (`dx = dy W`, `dW = dy^T x`, `db` the column
    /// sums) against Candle's gradients of the composed matmul and broadcast bias.
    #[test]
    fn linear_gradients_match_the_composed_linear() {
        use candle_core::Var;
        let x = Var::from_tensor(&randn(&[2, 5, 33], 8)).unwrap();
        let w = Var::from_tensor(&randn(&[17, 33], 9)).unwrap();
        let b = Var::from_tensor(&randn(&[17], 10)).unwrap();
        let weights = randn(&[2, 5, 17], 11);
        let loss = |y: &Tensor| (y * &weights).unwrap().sqr().unwrap().sum_all().unwrap();
        for bias in [Some(b.as_tensor()), None] {
            let ours = linear(&x, &w, bias).unwrap();
            let composed = x.broadcast_matmul(&w.t().unwrap()).unwrap();
            let composed = match bias {
                Some(b) => composed.broadcast_add(b).unwrap(),
                None => composed,
            };
            assert!(max_abs_diff(&ours, &composed) < 1e-4);
            let (g1, g2) = (
                loss(&ours).backward().unwrap(),
                loss(&composed).backward().unwrap(),
            );
            let mut vars = vec![&x, &w];
            if bias.is_some() {
                vars.push(&b);
            }
            for v in vars {
                let (a, r) = (g1.get(v).unwrap(), g2.get(v).unwrap());
                crate::test_util::assert_close(a, r, 1e-5, &format!("{:?}", v.dims()));
            }
            assert_eq!(g1.get(&b).is_some(), bias.is_some());
        }
    }
    #[test]
    fn linear_residual_matches_composition() {
        let x = randn(&[2, 5, 33], 11);
        let w = randn(&[17, 33], 12);
        let b = randn(&[17], 13);
        let r = randn(&[2, 5, 17], 14);
        for bias in [Some(&b), None] {
            let fast = linear_residual(&x, &w, bias, &r).unwrap();
            let reference = (&r + linear(&x, &w, bias).unwrap()).unwrap();
            assert!(max_abs_diff(&fast, &reference) < 1e-5);
        }
    }

    #[test]
    fn packed_self_attention_matches_composition() {
        let (b, t, heads, hd, prefix) = (2, 7, 3, 8, 2);
        let qkv = randn(&[b, t, 3 * heads * hd], 15);
        let angles = randn(&[t - prefix, hd / 2], 16);
        let angles = Tensor::cat(&[&angles, &angles], 1).unwrap();
        let (cos, sin) = (angles.cos().unwrap(), angles.sin().unwrap());
        let fast = packed_self_attention(&qkv, heads, prefix, &cos, &sin).unwrap();
        let f64s = |x: &Tensor| x.to_dtype(DType::F64).unwrap();
        let reference = packed_self_attention(&f64s(&qkv), heads, prefix, &f64s(&cos), &f64s(&sin))
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        assert_eq!(fast.dims(), &[b, t, heads * hd]);
        assert!(max_abs_diff(&fast, &reference) < 1e-5);
    }

    #[test]
    fn attention_matches_composition() {
        let q = randn(&[2, 3, 6, 8], 8);
        let k = randn(&[2, 3, 6, 8], 9);
        let v = randn(&[2, 3, 6, 5], 10);
        for causal in [false, true] {
            let fast = attention(&q, &k, &v, 0.3, causal).unwrap();
            // Force the composed path by asking for it on an f64 copy.
            let reference = attention(
                &q.to_dtype(DType::F64).unwrap(),
                &k.to_dtype(DType::F64).unwrap(),
                &v.to_dtype(DType::F64).unwrap(),
                0.3,
                causal,
            )
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
            assert!(max_abs_diff(&fast, &reference) < 1e-5, "causal={causal}");
        }
        // Causal: the first query sees only the first key, so its output is v[0].
        let out = attention(&q, &k, &v, 0.3, true).unwrap();
        let first = out.narrow(2, 0, 1).unwrap();
        let v0 = v.narrow(2, 0, 1).unwrap();
        assert!(max_abs_diff(&first, &v0) < 1e-6);
    }

    #[test]
    fn channel_norms_match_compositions() {
        let x = (randn(&[5, 3, 40], 11) + 2.0).unwrap();
        let w = randn(&[40], 12);
        let b = randn(&[40], 13);
        let r = randn(&[5, 3, 40], 14);
        for bias in [None, Some(&b)] {
            for residual in [None, Some(&r)] {
                let fast = rms_norm(&x, &w, bias, 1e-5, residual).unwrap();
                let x64 = x.to_dtype(DType::F64).unwrap();
                let to64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
                let reference = rms_norm(
                    &x64,
                    &to64(&w),
                    bias.map(to64).as_ref(),
                    1e-5,
                    residual.map(to64).as_ref(),
                )
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
                assert!(max_abs_diff(&fast, &reference) < 1e-5);
            }
        }
        let fast = channel_affine(&x, &w, &b, Some(&r)).unwrap();
        let reference = ((x.broadcast_mul(&w).unwrap().broadcast_add(&b).unwrap()) + &r).unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-5);
    }

    #[test]
    fn glu_silu_and_add_match_compositions() {
        let x = randn(&[4, 2, 18], 15);
        let fast = glu_silu(&x).unwrap();
        let reference = x
            .narrow(2, 0, 9)
            .unwrap()
            .mul(&x.narrow(2, 9, 9).unwrap().silu().unwrap())
            .unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-5);
        let y = randn(&[4, 2, 18], 16);
        assert!(max_abs_diff(&add(&x, &y).unwrap(), &(&x + &y).unwrap()) < 1e-6);
    }
}
