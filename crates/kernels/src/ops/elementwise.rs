//! Elementwise kernels: the activations (GELU in both forms, SiLU, ReLU) with their
//! backward passes, GLU-SiLU and the plain sum of two tensors.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, D};
use rayon::prelude::*;

use super::numerics::fast_exp;
use crate::cpu::{f32_slice, fast_path, CResult, F32Inputs, F32Kernel, KernelOp, CHUNK};
use crate::simd::with_best_simd;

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

    /// The function over `xs` in place, 16 lanes at a time. A GEMM calls it on each finished
    /// row of 32: a plain loop, vectorised 64 wide, ran such short rows in its scalar tail.
    pub(crate) fn apply_in_place(self, xs: &mut [f32]) {
        #[inline(always)]
        fn lanes(xs: &mut [f32], f: impl Fn(f32) -> f32) {
            let mut chunks = xs.chunks_exact_mut(16);
            for chunk in &mut chunks {
                chunk.iter_mut().for_each(|x| *x = f(*x));
            }
            chunks.into_remainder().iter_mut().for_each(|x| *x = f(*x));
        }
        with_best_simd!(match self {
            Unary::GeluErf => lanes(xs, gelu_erf_scalar),
            Unary::GeluTanh => lanes(xs, gelu_tanh_scalar),
            Unary::Silu => lanes(xs, silu_scalar),
            Unary::Relu => lanes(xs, |x| x.max(0.0)),
        })
    }

    /// The same function composed from Candle operations.
    pub(crate) fn reference(self, x: &Tensor) -> CResult<Tensor> {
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

impl F32Kernel<2> for UnaryGrad {
    const NAME: &'static str = "unidwm-unary-grad";
    const INPUTS: [&'static str; 2] = ["activation input", "activation gradient"];

    fn forward(&self, [(x, x_layout), (g, _)]: F32Inputs<2>) -> CResult<(CpuStorage, Shape)> {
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
            .apply_op2_no_bwd(&grad_res.contiguous()?, &KernelOp(UnaryGrad(*self)))?;
        Ok(Some(grad))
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

impl F32Kernel<2> for AddOp {
    const NAME: &'static str = "unidwm-add";
    const INPUTS: [&'static str; 2] = ["add lhs", "add rhs"];

    fn forward(&self, [(a, l1), (b, _)]: F32Inputs<2>) -> CResult<(CpuStorage, Shape)> {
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
        a.contiguous()?
            .apply_op2_no_bwd(&b.contiguous()?, &KernelOp(AddOp))
    } else {
        a + b
    }
}
