//! Grouped 1x1 convolution as one small GEMM per group.

use candle_core::{CpuStorage, Shape, Tensor};
use rayon::prelude::*;

use super::nchw::{nchw_to_nhwc, nhwc_to_nchw};
use crate::bf16::{self, StridedMatrix};
use crate::cpu::{fast_path, CResult, F32Inputs, F32Kernel, KernelOp, SendPtr};
use crate::precision::Compute;

/// Grouped 1x1 convolution without bias on channel-last tensors: each of `groups` blocks of
/// channels gets its own `[C_out/g, C_in/g]` matrix.
#[derive(Debug, Clone)]
pub struct GroupedPointwise {
    /// PyTorch layout `[C_out, C_in / groups]`.
    weight: Tensor,
    groups: usize,
    compute: Compute,
}

impl GroupedPointwise {
    /// From a PyTorch `Conv2d(k=1, groups)` weight `[C_out, C_in / groups, 1, 1]`.
    pub fn from_torch(weight: &Tensor, groups: usize, compute: Compute) -> CResult<Self> {
        let (co, cig, kh, kw) = weight.dims4()?;
        if kh != 1 || kw != 1 || groups == 0 || co % groups != 0 {
            candle_core::bail!("grouped pointwise conv: expected a [C_out, C_in/g, 1, 1] weight");
        }
        Ok(Self {
            weight: weight.reshape((co, cig))?.contiguous()?,
            groups,
            compute,
        })
    }

    pub fn forward_reference(&self, x: &Tensor) -> CResult<Tensor> {
        let (co, cig) = self.weight.dims2()?;
        let w = self.weight.reshape((co, cig, 1, 1))?;
        nchw_to_nhwc(&nhwc_to_nchw(x)?.conv2d(&w, 0, 1, 1, self.groups)?)
    }

    /// `x`: `[..., C_in]` -> `[..., C_out]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        if !fast_path(&[x, &self.weight]) {
            return self.forward_reference(x);
        }
        x.contiguous()?.apply_op2_no_bwd(
            &self.weight,
            &KernelOp(GroupedPointwiseOp {
                groups: self.groups,
                compute: self.compute,
            }),
        )
    }
}

struct GroupedPointwiseOp {
    groups: usize,
    compute: Compute,
}

impl F32Kernel<2> for GroupedPointwiseOp {
    const NAME: &'static str = "unidwm-grouped-pointwise";
    const INPUTS: [&'static str; 2] = ["grouped pointwise input", "grouped pointwise weight"];

    fn forward(&self, [(x, l1), (w, l2)]: F32Inputs<2>) -> CResult<(CpuStorage, Shape)> {
        let (co, cig) = l2.shape().dims2()?;
        let dims = l1.shape().dims();
        let ci = *dims.last().unwrap_or(&0);
        let g = self.groups;
        if ci != cig * g {
            candle_core::bail!(
                "grouped pointwise: {ci} input channels, expected {}",
                cig * g
            );
        }
        let cog = co / g;
        let rows = x.len() / ci.max(1);
        let mut out = vec![0f32; rows * co];
        let dst = SendPtr(out.as_mut_ptr());
        let compute = self.compute;
        (0..g).into_par_iter().for_each(|gi| {
            // SAFETY: group gi writes only columns gi*cog..(gi+1)*cog of the [rows, co]
            // output; lhs is the [rows, cig] column block of x (row stride ci); rhs is the
            // transpose of the group's [cog, cig] weight block.
            unsafe {
                bf16::matmul(
                    compute,
                    rows,
                    cog,
                    cig,
                    StridedMatrix::new(dst.get().add(gi * cog), 1, co as isize),
                    false,
                    StridedMatrix::new(x.as_ptr().add(gi * cig), 1, ci as isize),
                    StridedMatrix::new(w.as_ptr().add(gi * cog * cig), cig as isize, 1),
                    0.0,
                    1.0,
                    gemm::Parallelism::None,
                );
            }
        });
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("rank >= 1") = co;
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}
