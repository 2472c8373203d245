//! Convolutions on channel-last (`[N, H, W, C]`) f32 tensors, with CPU kernels for the cases
//! where Candle's generic path is slow:
//!
//! * [`Conv2d`]: dense k x k convolution ("same" padding) as k GEMMs over a padded copy of
//!   the input, without an im2col buffer: in channel-last layout the k taps of one kernel row
//!   are contiguous in memory, so each kernel row is one GEMM with K = k * C_in whose
//!   left-hand rows overlap. A 1x1 convolution is a single GEMM ([`ops::linear`]); a strided
//!   one is one GEMM over the im2col patches of the pixels it keeps.
//! * [`DepthwiseConv2d`]: groups == channels. Candle's grouped convolution runs one convolution
//!   per group (thousands of calls for GLUMBConv); here every output pixel is a vectorised
//!   multiply-add over all channels, rows split over threads.
//! * [`GroupedPointwise`]: a grouped 1x1 convolution as one small GEMM per group.
//!
//! Every layer also runs through ordinary Candle operations (NCHW `conv2d`) when the fast path
//! does not apply (another device or dtype); that path is the reference the kernels are tested
//! against.
//!
//! One idea per submodule: [`Conv2d`] chooses among its kernels (for 3x3, Winograd F(2x2, 3x3)
//! under f32 and F(2, 3) down the columns under AVX512-BF16; GEMMs over kernel rows for other
//! sizes and AMX; a strided im2col for stride > 1; im2col for training); the other layers,
//! the channel-last rearrangements and the bilinear resize stand alone. This file only
//! declares them and re-exports their public items.
//!
//! [`ops::linear`]: crate::ops::linear

mod dense;
mod depthwise;
mod grouped;
mod im2col;
mod kernel_rows;
mod nchw;
mod patch_transpose;
mod rearrange;
mod resize;
mod row_pairs;
#[cfg(test)]
mod tests;
mod winograd;

pub use dense::Conv2d;
pub use depthwise::DepthwiseConv2d;
pub use grouped::GroupedPointwise;
pub use patch_transpose::PatchConvTranspose2d;
pub use rearrange::{
    channel_group_mean, channel_repeat_interleave, pixel_shuffle, pixel_unshuffle,
};
pub use resize::resize_bilinear_align_corners;
