//! bf16 compute on the CPU's matrix units, as PyTorch's CPU autocast does it: GEMM inputs
//! rounded to bf16 (weights once, packed; activations per call), products accumulated in f32,
//! everything else (norms, softmax, activations, residuals) left in f32.
//!
//! * [`Precision`] is what the user asks for (`--precision f32|bf16|auto`, `UNIDWM_PRECISION`);
//!   [`Compute`] is what runs, resolved against the CPU by [`Precision::resolve`].
//! * [`gemm`] holds the kernels: AMX tiles (`tdpbf16ps`, stable `asm!`) or AVX512-BF16 dot
//!   products (`vdpbf16ps`), over one packed layout.
//! * There is no process-wide choice: whoever builds a model resolves a [`Compute`] and hands
//!   it to the layers, which keep it, so two models at two precisions live side by side in
//!   one process. [`Compute::F32`] is the bit-for-bit reference.

pub mod gemm;
mod precision;

use std::sync::{Arc, OnceLock};

pub use gemm::{matmul, PackedB, StridedMatrix};
pub use precision::{features, Compute, Features, Kernel, Precision, KERNEL_ENV};

/// A layer's weights in bf16, packed once (on first use under bf16) and shared by clones of
/// the layer: one [`PackedB`] per GEMM the layer runs (one for a linear layer, 16 for a
/// Winograd convolution, k for a k x k convolution over kernel rows).
#[derive(Debug, Clone, Default)]
pub struct PackedCache(Arc<OnceLock<Vec<PackedB>>>);

impl PackedCache {
    pub fn get_or_pack(&self, pack: impl FnOnce() -> Vec<PackedB>) -> &[PackedB] {
        self.0.get_or_init(pack)
    }

    /// The packed weights, if packed already.
    pub fn get(&self) -> Option<&[PackedB]> {
        self.0.get().map(Vec::as_slice)
    }
}
