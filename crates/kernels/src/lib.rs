//! The CPU kernels under the models: f32 fast paths (GEMMs with fused epilogues, norms,
//! attention), the convolutions of DC-AE and the geometry decoder, and the bf16 GEMMs on AMX
//! and AVX512-BF16. Which of them runs is a [`precision::Compute`] value that the caller holds and
//! passes in; nothing here keeps a process-wide choice.

mod amx;
pub mod bf16;
pub mod conv;
mod cpu;
pub mod int8;
pub mod ops;
pub mod packed;
pub mod precision;
pub mod selection;
mod simd;
pub mod testing;
