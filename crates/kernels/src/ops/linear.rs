//! `y = x W^T + b` on one GEMM that accumulates onto the bias or a residual stream, in f32
//! (gemm), bf16 (the packed kernels of [`crate::bf16`]) or int8 ([`crate::int8`]), with a
//! backward pass for training.

use candle_core::{CpuStorage, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::simd::with_best_simd;

use super::{expand, fused, Unary};
use crate::bf16::gemm::{matmul_packed_sum, RowPost, RowsIn};
use crate::bf16::PackedB;
use crate::cpu::{fast_path, CResult, F32Inputs, F32Kernel, KernelOp, CHUNK};
use crate::int8::{self, PackedI8};
use crate::packed::PackedCache;
use crate::precision::{Compute, Int8Kernel, Kernel};

/// `y = x W^T + b` as one GEMM that accumulates onto the bias (no separate broadcast pass).
/// Under bf16 the GEMM reads the weight packed once in `cache` (or packed per call without one).
struct LinearOp {
    compute: Compute,
    cache: Option<PackedCache>,
    /// An activation applied to the output (inference only: the op has no backward with it).
    act: Option<Unary>,
}

impl LinearOp {
    fn new(compute: Compute, cache: Option<&PackedCache>) -> Self {
        Self {
            compute,
            cache: cache.cloned(),
            act: None,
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

impl<'a> Accumulate<'a> {
    /// The bias and the residual, each if any.
    fn bias_and_residual(self) -> (Option<&'a [f32]>, Option<&'a [f32]>) {
        match self {
            Accumulate::Nothing => (None, None),
            Accumulate::Bias(b) => (Some(b), None),
            Accumulate::Residual(r, b) => (b, Some(r)),
        }
    }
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
    check_addend(onto, rows, out_features)?;
    let dst = match op.compute {
        _ if rows == 0 || out_features == 0 => Vec::new(),
        Compute::Bf16(kernel) => {
            bf16_linear(op, kernel, (rows, in_features, out_features), x, w, onto)
        }
        Compute::Int8 { kernel, .. } => {
            int8_linear(op, kernel, (rows, in_features, out_features), x, w, onto)
        }
        Compute::F32 => {
            let mut dst = output_onto(onto, rows, out_features);
            let read_dst = !matches!(onto, Accumulate::Nothing);
            f32_linear((rows, in_features, out_features), x, w, &mut dst, read_dst);
            if let Some(act) = op.act {
                dst.par_chunks_mut(CHUNK)
                    .for_each(|chunk| act.apply_in_place(chunk));
            }
            dst
        }
    };
    let mut out_dims = dims.to_vec();
    *out_dims
        .last_mut()
        .expect("linear input has a last dimension") = out_features;
    Ok((CpuStorage::F32(dst), Shape::from_dims(&out_dims)))
}

/// Fails unless the bias has `out_features` values and the residual `rows x out_features`.
fn check_addend(onto: Accumulate, rows: usize, out_features: usize) -> CResult<()> {
    let (bias, residual) = onto.bias_and_residual();
    if bias.is_some_and(|b| b.len() != out_features)
        || residual.is_some_and(|r| r.len() != rows * out_features)
    {
        candle_core::bail!(
            "linear: bias or residual of the wrong size for a [{rows}, {out_features}] output"
        );
    }
    Ok(())
}

/// `act(x W^T (+ residual + bias))` under bf16, the weight packed once in the op's cache (or
/// per call without one). The GEMM adds the bias and residual to each finished block, and
/// applies the activation, as it writes it, so the output is written once and never read.
fn bf16_linear(
    op: &LinearOp,
    kernel: Kernel,
    (rows, in_features, out_features): (usize, usize, usize),
    x: &[f32],
    w: &[f32],
    onto: Accumulate,
) -> Vec<f32> {
    let pack = || vec![PackedB::from_linear_weight(w, out_features, in_features)];
    let per_call;
    let packed = match &op.cache {
        Some(cache) => &cache.get_or_pack(pack)[0],
        None => {
            per_call = pack();
            &per_call[0]
        }
    };
    let len = rows * out_features;
    // SAFETY: `matmul_packed_sum` writes every element of its `rows x out_features` output.
    unsafe {
        written_output(op.act, len, |out, post| {
            let rows_in = RowsIn::F32(x);
            let addends = onto.bias_and_residual();
            let size = (rows, out_features);
            matmul_packed_sum(kernel, size, out, addends, post, rows_in, packed, true);
        })
    }
}

/// `act(x W^T (+ residual + bias))` under int8: the weight rounded and packed once in the op's
/// cache (or per call without one), the rows rounded per call; the bias, residual and
/// activation applied as each row of the product is scaled back to f32.
fn int8_linear(
    op: &LinearOp,
    kernel: Int8Kernel,
    (rows, in_features, out_features): (usize, usize, usize),
    x: &[f32],
    w: &[f32],
    onto: Accumulate,
) -> Vec<f32> {
    let pack = || PackedI8::from_linear_weight(w, out_features, in_features);
    let per_call;
    let packed = match &op.cache {
        Some(cache) => cache.get_or_pack_int8(pack),
        None => {
            per_call = pack();
            &per_call
        }
    };
    let len = rows * out_features;
    // SAFETY: `matmul_quantized` writes every element of its `rows x out_features` output.
    unsafe {
        written_output(op.act, len, |out, post| {
            let addends = onto.bias_and_residual();
            let size = (rows, out_features);
            int8::matmul_quantized(kernel, size, out, addends, post, x, packed, true);
        })
    }
}

/// A fresh output of `len` values that `product` writes, handed the activation (if any) as
/// the GEMM's row post-op: the reduced-precision GEMMs apply it as they write each row.
///
/// # Safety
/// `product` must write every element of the slice it gets.
unsafe fn written_output(
    act: Option<Unary>,
    len: usize,
    product: impl FnOnce(&mut [std::mem::MaybeUninit<f32>], Option<RowPost<'_>>),
) -> Vec<f32> {
    let mut dst: Vec<f32> = Vec::with_capacity(len);
    let act = act.map(|act| move |_: usize, _: usize, row: &mut [f32]| act.apply_in_place(row));
    product(
        &mut dst.spare_capacity_mut()[..len],
        act.as_ref().map(|f| f as RowPost<'_>),
    );
    // SAFETY: `product` wrote every element (the caller's promise).
    unsafe { dst.set_len(len) };
    dst
}

/// `dst (+)= x W^T` in f32, through `gemm`'s main kernel at any row count.
fn f32_linear(
    (rows, in_features, out_features): (usize, usize, usize),
    x: &[f32],
    w: &[f32],
    dst: &mut [f32],
    read_dst: bool,
) {
    // `gemm` takes dot-product paths for tiny problems (one row, or rows x out <= 256), which
    // sum in another order than its main kernel. Padding the rows keeps every call on the
    // main kernel, so a row's result does not depend on how many rows are batched with it
    // (the server batches requests).
    let padded_rows = rows.max(2).max(256 / out_features + 1);
    if padded_rows > rows {
        let mut x_padded = vec![0f32; padded_rows * in_features];
        x_padded[..x.len()].copy_from_slice(x);
        let mut dst_padded = vec![0f32; padded_rows * out_features];
        dst_padded[..dst.len()].copy_from_slice(dst);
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
        f32_linear_gemm((rows, in_features, out_features), x, w, dst, read_dst);
    }
}

/// The f32 output buffer, holding what the product is added onto: zeros (which the product
/// overwrites), the bias in every row, or the residual plus the bias (sizes checked by
/// [`check_addend`]). The latter two are written into fresh memory rather than over zeros:
/// zeroing a buffer only to overwrite it was a pass of its own (2-3 % of a DINOv3 forward, as
/// `memset`).
fn output_onto(onto: Accumulate, rows: usize, out_features: usize) -> Vec<f32> {
    let len = rows * out_features;
    if matches!(onto, Accumulate::Nothing) {
        return vec![0f32; len];
    }
    let rows_per_task = (CHUNK / out_features.max(1)).max(1);
    let mut dst: Vec<f32> = Vec::with_capacity(len);
    let spare = &mut dst.spare_capacity_mut()[..len];
    match onto {
        Accumulate::Nothing => {} // returned above
        Accumulate::Bias(b) => spare.par_chunks_mut(out_features).for_each(|row| {
            for (d, v) in row.iter_mut().zip(b) {
                d.write(*v);
            }
        }),
        Accumulate::Residual(r, bias) => spare
            .par_chunks_mut(rows_per_task * out_features)
            .zip(r.par_chunks(rows_per_task * out_features))
            .for_each(|(d, r)| match bias {
                Some(b) => with_best_simd!(for (drow, rrow) in d
                    .chunks_exact_mut(out_features)
                    .zip(r.chunks_exact(out_features))
                {
                    for ((o, rv), bv) in drow.iter_mut().zip(rrow).zip(b) {
                        o.write(rv + bv);
                    }
                }),
                None => {
                    for (o, v) in d.iter_mut().zip(r) {
                        o.write(*v);
                    }
                }
            }),
    }
    // SAFETY: every one of the `len` elements was written above (the bias has `out_features`
    // values and the residual `len`, checked by `check_addend`).
    unsafe { dst.set_len(len) };
    dst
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

impl F32Kernel<2> for LinearOp {
    const NAME: &'static str = "unidwm-linear";
    const INPUTS: [&'static str; 2] = ["linear input", "linear weight"];

    fn forward(&self, [(x, l1), (w, l2)]: F32Inputs<2>) -> CResult<(CpuStorage, Shape)> {
        linear_cpu(self, x, l1, w, Accumulate::Nothing, l2.dims()[0])
    }

    fn backward(&self, [x, w]: [&Tensor; 2], grad: &Tensor) -> CResult<[Option<Tensor>; 2]> {
        let (dx, dw, _) = linear_backward(x, w, grad, false)?;
        Ok([Some(dx), Some(dw)])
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

impl F32Kernel<3> for LinearOp {
    const NAME: &'static str = "unidwm-linear-bias";
    const INPUTS: [&'static str; 3] = ["linear input", "linear weight", "linear bias"];

    fn forward(&self, [(x, l1), (w, l2), (b, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        linear_cpu(self, x, l1, w, Accumulate::Bias(b), l2.dims()[0])
    }

    fn backward(&self, [x, w, _b]: [&Tensor; 3], grad: &Tensor) -> CResult<[Option<Tensor>; 3]> {
        let (dx, dw, db) = linear_backward(x, w, grad, true)?;
        Ok([Some(dx), Some(dw), db])
    }
}

/// `x W^T + b` for `x` of any rank; `weight` is `[out, in]`.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> CResult<Tensor> {
    linear_cached(x, weight, bias, Compute::F32, None)
}

/// [`linear`], with the weight's bf16 packing kept in `cache` (see [`PackedCache`]).
pub fn linear_cached(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    compute: Compute,
    cache: Option<&PackedCache>,
) -> CResult<Tensor> {
    let mut all = vec![x, weight];
    all.extend(bias);
    if fast_path(&all) {
        let x = x.contiguous()?;
        let weight = weight.contiguous()?;
        let op = LinearOp::new(compute, cache);
        match bias {
            Some(b) => x.apply_op3_no_bwd(&weight, &b.contiguous()?, &KernelOp(op)),
            None => x.apply_op2_no_bwd(&weight, &KernelOp(op)),
        }
    } else if fused::applies(&all) && x.rank() >= 1 {
        // Training on the CPU: the same kernel, with a backward pass (one node, no bias
        // broadcast or reshapes in the graph).
        let x = x.contiguous()?;
        let weight = weight.contiguous()?;
        let op = LinearOp::new(compute, cache);
        match bias {
            Some(b) => x.apply_op3(&weight, &b.contiguous()?, KernelOp(op)),
            None => x.apply_op2(&weight, KernelOp(op)),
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

/// `act(x W^T + b)`, the activation fused into the GEMM's writes under bf16 and run over the
/// output in place under f32: no second pass over memory, no second buffer. Inference only;
/// with gradients (training) it is the composition of [`linear_cached`] and `act`.
pub fn linear_activated(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    act: Unary,
    compute: Compute,
    cache: Option<&PackedCache>,
) -> CResult<Tensor> {
    let mut all = vec![x, weight];
    all.extend(bias);
    if !fast_path(&all) {
        return act.forward(&linear_cached(x, weight, bias, compute, cache)?);
    }
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    let op = LinearOp {
        act: Some(act),
        ..LinearOp::new(compute, cache)
    };
    match bias {
        Some(b) => x.apply_op3_no_bwd(&weight, &b.contiguous()?, &KernelOp(op)),
        None => x.apply_op2_no_bwd(&weight, &KernelOp(op)),
    }
}

/// `residual + x W^T + b` in one GEMM pass (the residual stream is the GEMM's accumulator).
struct LinearResidualOp {
    bias: Option<Vec<f32>>,
    linear: LinearOp,
}

impl F32Kernel<3> for LinearResidualOp {
    const NAME: &'static str = "unidwm-linear-residual";
    const INPUTS: [&'static str; 3] = ["linear input", "linear weight", "residual"];

    fn forward(&self, [(x, l1), (w, l2), (r, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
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
    linear_residual_cached(x, weight, bias, residual, Compute::F32, None)
}

/// [`linear_residual`], with the weight's bf16 packing kept in `cache`.
pub fn linear_residual_cached(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    residual: &Tensor,
    compute: Compute,
    cache: Option<&PackedCache>,
) -> CResult<Tensor> {
    let mut all = vec![x, weight, residual];
    all.extend(bias);
    if fast_path(&all) {
        let op = LinearResidualOp {
            bias: bias.map(|b| b.to_vec1::<f32>()).transpose()?,
            linear: LinearOp::new(compute, cache),
        };
        let y = x.contiguous()?.apply_op3_no_bwd(
            &weight.contiguous()?,
            &residual.contiguous()?,
            &KernelOp(op),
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
