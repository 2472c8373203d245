//! int8 linear layers, dynamically quantised as PyTorch's `quantize_dynamic` and
//! onnxruntime's `MatMulInteger` do it: weights rounded once to int8 per output channel
//! (symmetric, scale `max |w| / 127`), activations rounded per call to 7 bits per row
//! (asymmetric, 128 levels over the row's range widened to hold 0, so that 0 is exact), the
//! products summed exactly in 32-bit integers and scaled back to f32 once per element, where
//! the bias, the residual and the activation are applied. Norms, softmax, attention's own
//! products and the convolutions stay f32, and so does the trajectory DiT (the world model
//! keeps its planner's head in f32 under int8).
//!
//! Per row rather than per tensor (PyTorch's choice) keeps one token's outliers from
//! coarsening every other token's grid; the integer products are exact, so every kernel gives
//! the same bits and the only error is the rounding of the two inputs.
//!
//! * `quantize`: the two roundings, the packed weight ([`PackedI8`]), and their inverses for
//!   the self-check and the tests.
//! * `gemm`: the driver that splits the product into parallel tasks and writes the output.
//! * `avx2`: the AVX2 register block (`vpmaddubsw`, `vpmaddwd`).
//! * `vnni`: the AVX512-VNNI and AVX-VNNI register blocks (`vpdpbusd`).
//! * `amx`: the AMX-INT8 register block (`tdpbusd`), with `vnni`'s for the last quads.

mod amx;
mod avx2;
mod gemm;
mod quantize;
#[cfg(test)]
mod tests;
mod vnni;

pub use gemm::{matmul_quantized, RowPost};
pub use quantize::{dequantized_rows, dequantized_weight, quantize_rows, PackedI8, QuantizedRows};
