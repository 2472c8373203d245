//! [`Conv2d`]: the dense convolution layer, and the choice of kernel its weights are prepared
//! for.

use candle_core::Tensor;

use super::im2col::{im2col_conv2d, strided_patches};
use super::kernel_rows::ConvSameOp;
use super::nchw::{nchw_to_nhwc, nhwc_to_nchw};
use super::row_pairs::{self, row_pair_weights, RowPairsOp};
use super::winograd::{winograd_weights, WinogradOp};
use crate::cpu::{fast_path, CResult, KernelOp};
use crate::ops;
use crate::packed::PackedCache;
use crate::precision::{Compute, Kernel};

/// Dense 2D convolution with "same" padding (`k / 2`) on channel-last tensors.
#[derive(Debug, Clone)]
pub struct Conv2d {
    form: ConvForm,
    bias: Tensor,
    kernel: usize,
    stride: usize,
    out_channels: usize,
    /// The precision its GEMMs run at.
    compute: Compute,
    /// The GEMM weights in bf16, packed on first use under bf16 compute.
    packed: PackedCache,
}

/// The weight, prepared once for the kernel that will run it.
#[derive(Debug, Clone)]
enum ConvForm {
    /// PyTorch's `[C_out, C_in, k, k]`, run by Candle's conv2d (devices and dtypes without a
    /// fast kernel) or, for training, by `im2col_conv2d`.
    Torch(Tensor),
    /// Stride > 1: `[C_out, k * k * C_in]` (taps `(ky, kx, c)`), a linear layer over each
    /// output pixel's strided im2col patch. Candle's conv2d took 71 ms for the paper geometry
    /// decoder's stride-2 1024-channel convolution, in f32 whatever the layer's precision.
    Strided(Tensor),
    /// k = 1: `[C_out, C_in]`, a linear layer over channels.
    Linear(Tensor),
    /// k = 3 under f32: Winograd F(2x2, 3x3) weights `U = G g G^T`, `[16, C_in, C_out]`.
    Winograd(Tensor),
    /// k = 3 under AVX512-BF16, `C_in` a multiple of 32: Winograd F(2, 3) down the kernel
    /// columns, `[4, 3 C_in, C_out]` ([`row_pairs`]).
    RowPairs(Tensor, Kernel),
    /// Other k: `[k, k * C_in, C_out]`; row `dx * C_in + c` of slab `dy` is `w[:, c, dy, dx]`.
    Rows(Tensor),
}

impl Conv2d {
    /// From a PyTorch `Conv2d` weight `[C_out, C_in, k, k]` (odd k, padding k / 2).
    /// `compute` is the precision it will run at (f32 for int8), fixed here because it decides
    /// the weights' form (F(2x2, 3x3) Winograd only under f32).
    pub fn from_torch(
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: usize,
        compute: Compute,
    ) -> CResult<Self> {
        // int8 quantises linear layers only, as PyTorch's dynamic quantisation does: a
        // convolution (1 x 1 ones included) runs in f32 under it.
        let compute = compute.unquantized();
        let (co, ci, kh, kw) = weight.dims4()?;
        if kh != kw || kh % 2 == 0 || stride == 0 {
            candle_core::bail!("conv2d: only odd square kernels and positive strides supported");
        }
        let bias = match bias {
            Some(b) => b.contiguous()?,
            None => Tensor::zeros(co, weight.dtype(), weight.device())?,
        };
        let form = if !fast_path(&[weight, &bias]) {
            ConvForm::Torch(weight.contiguous()?)
        } else if stride != 1 {
            ConvForm::Strided(
                weight
                    .permute((0, 2, 3, 1))?
                    .reshape((co, kh * kw * ci))?
                    .contiguous()?,
            )
        } else if kh == 1 {
            ConvForm::Linear(weight.reshape((co, ci))?.contiguous()?)
        } else if kh == 3 && compute == Compute::F32 {
            ConvForm::Winograd(winograd_weights(weight)?)
        } else if kh == 3 && compute == Compute::Bf16(Kernel::Avx512Bf16) && row_pairs::fits(ci) {
            // Not F(2x2, 3x3) under bf16: its transformed operands lose more to bf16 rounding
            // (DC-AE decoder error 1.7x autocast's; docs/precision.md). Not on AMX, whose
            // tiles make the extra multiplies of the direct form cheap.
            ConvForm::RowPairs(row_pair_weights(weight)?, Kernel::Avx512Bf16)
        } else {
            ConvForm::Rows(weight.permute((2, 3, 1, 0))?.contiguous()?.reshape((
                kh,
                kw * ci,
                co,
            ))?)
        };
        Ok(Self {
            form,
            bias,
            kernel: kh,
            stride,
            out_channels: co,
            compute,
            packed: PackedCache::default(),
        })
    }

    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// `x`: `[N, H, W, C_in]` -> `[N, H', W', C_out]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let fast = || -> CResult<Tensor> {
            if !fast_path(&[x]) {
                candle_core::bail!("conv2d: weights are prepared for f32 CPU input");
            }
            x.contiguous()
        };
        match &self.form {
            ConvForm::Torch(w) if x.device().is_cpu() && (x.track_op() || w.track_op()) => {
                im2col_conv2d(x, w, &self.bias, self.stride)
            }
            ConvForm::Torch(w) => {
                let y = nhwc_to_nchw(x)?.conv2d(w, self.kernel / 2, self.stride, 1, 1)?;
                let y = y.broadcast_add(&self.bias.reshape((1, self.out_channels, 1, 1))?)?;
                nchw_to_nhwc(&y)
            }
            ConvForm::Linear(w) => {
                ops::linear_cached(x, w, Some(&self.bias), self.compute, Some(&self.packed))
            }
            ConvForm::Strided(w) => ops::linear_cached(
                &strided_patches(&fast()?, self.kernel, self.stride)?,
                w,
                Some(&self.bias),
                self.compute,
                Some(&self.packed),
            ),
            ConvForm::Winograd(u) => fast()?.apply_op3_no_bwd(
                u,
                &self.bias,
                &KernelOp(WinogradOp {
                    compute: self.compute,
                    packed: &self.packed,
                }),
            ),
            ConvForm::RowPairs(u, kernel) => fast()?.apply_op3_no_bwd(
                u,
                &self.bias,
                &KernelOp(RowPairsOp {
                    kernel: *kernel,
                    packed: &self.packed,
                }),
            ),
            ConvForm::Rows(w) => fast()?.apply_op3_no_bwd(
                w,
                &self.bias,
                &KernelOp(ConvSameOp {
                    kernel: self.kernel,
                    compute: self.compute,
                    packed: &self.packed,
                }),
            ),
        }
    }
}
