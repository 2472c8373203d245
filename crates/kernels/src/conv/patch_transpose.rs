//! [`PatchConvTranspose2d`]: a transposed convolution whose kernel equals its stride, as one
//! GEMM and a pixel shuffle.

use candle_core::Tensor;

use super::rearrange::pixel_shuffle;
use crate::ops;
use crate::packed::PackedCache;
use crate::precision::Compute;

use crate::cpu::CResult;

/// Transposed convolution whose kernel equals its stride, without padding (DPT's x2 / x4
/// resize layers), on channel-last tensors. The k x k output patches of different input pixels
/// do not overlap, so the layer is one GEMM to `C_out k^2` channels and a pixel shuffle.
#[derive(Debug, Clone)]
pub struct PatchConvTranspose2d {
    /// `[C_out k^2, C_in]`; row `c k^2 + i k + j` is `w[:, c, i, j]`, pixel shuffle's order.
    weight: Tensor,
    /// `[C_out k^2]`: each output channel's bias repeated over its k^2 patch positions.
    bias: Option<Tensor>,
    kernel: usize,
    compute: Compute,
    packed: PackedCache,
}

impl PatchConvTranspose2d {
    /// From a PyTorch `ConvTranspose2d` weight `[C_in, C_out, k, k]` with stride k, padding 0.
    pub fn from_torch(weight: &Tensor, bias: Option<&Tensor>, compute: Compute) -> CResult<Self> {
        let (ci, co, kh, kw) = weight.dims4()?;
        if kh != kw || kh == 0 {
            candle_core::bail!("patch conv transpose: only square kernels supported");
        }
        let kk = kh * kw;
        let bias = match bias {
            Some(b) => Some(b.reshape((co, 1))?.broadcast_as((co, kk))?.flatten_all()?),
            None => None,
        };
        Ok(Self {
            weight: weight.reshape((ci, co * kk))?.t()?.contiguous()?,
            bias: bias.map(|b| b.contiguous()).transpose()?,
            kernel: kh,
            // A convolution: f32 under int8, which quantises linear layers only.
            compute: compute.unquantized(),
            packed: PackedCache::default(),
        })
    }

    /// `x`: `[N, H, W, C_in]` -> `[N, H k, W k, C_out]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        pixel_shuffle(
            &ops::linear_cached(
                x,
                &self.weight,
                self.bias.as_ref(),
                self.compute,
                Some(&self.packed),
            )?,
            self.kernel,
        )
    }
}
