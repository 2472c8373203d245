//! bf16 compute on the CPU's matrix units, as PyTorch's CPU autocast does it: GEMM inputs
//! rounded to bf16 (weights once, packed; activations per call), products accumulated in f32,
//! everything else (norms, softmax, activations, residuals) left in f32.
//!
//! * What the user asks for and what runs ([`crate::precision`]) sit below this module; a
//!   [`crate::precision::Compute::Bf16`] names one of the kernels here.
//! * [`gemm`] holds the kernels: AMX tiles (`tdpbf16ps`, stable `asm!`) or AVX512-BF16 dot
//!   products (`vdpbf16ps`), over one packed layout.
//! * There is no process-wide choice: whoever builds a model resolves a `Compute` and hands
//!   it to the layers, which keep it, so two models at two precisions live side by side in
//!   one process. [`crate::precision::Compute::F32`] is the bit-for-bit reference.

pub mod gemm;

pub use gemm::{matmul, PackedB, StridedMatrix};
