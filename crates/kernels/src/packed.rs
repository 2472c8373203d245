//! A layer's weights packed once for the reduced-precision path it runs: bf16 panels for the
//! bf16 kernels, int8 panels with their scales for the int8 ones. Packed on first use and
//! shared by clones of the layer. Above both `bf16` and `int8`, whose layouts it holds.

use std::sync::{Arc, OnceLock};

use crate::bf16::PackedB;
use crate::int8::PackedI8;

/// One [`PackedB`] per GEMM the layer runs under bf16 (one for a linear layer, 16 for a
/// Winograd convolution, k for a k x k convolution over kernel rows), or one [`PackedI8`]
/// under int8 (linear layers only). A layer runs one compute path, so at most one of the two
/// is ever filled.
#[derive(Debug, Clone, Default)]
pub struct PackedCache {
    bf16: Arc<OnceLock<Vec<PackedB>>>,
    int8: Arc<OnceLock<PackedI8>>,
}

impl PackedCache {
    pub fn get_or_pack(&self, pack: impl FnOnce() -> Vec<PackedB>) -> &[PackedB] {
        self.bf16.get_or_init(pack)
    }

    /// The bf16 packed weights, if packed already.
    pub fn get(&self) -> Option<&[PackedB]> {
        self.bf16.get().map(Vec::as_slice)
    }

    pub fn get_or_pack_int8(&self, pack: impl FnOnce() -> PackedI8) -> &PackedI8 {
        self.int8.get_or_init(pack)
    }
}
