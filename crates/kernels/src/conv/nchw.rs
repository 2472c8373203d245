//! Conversions between the channel-last layout of this module's layers and Candle's NCHW, for
//! the paths that run Candle's own convolutions (the references and the fallbacks).

use candle_core::Tensor;

use crate::cpu::CResult;

pub(super) fn nhwc_to_nchw(x: &Tensor) -> CResult<Tensor> {
    x.permute((0, 3, 1, 2))?.contiguous()
}

pub(super) fn nchw_to_nhwc(x: &Tensor) -> CResult<Tensor> {
    x.permute((0, 2, 3, 1))?.contiguous()
}
