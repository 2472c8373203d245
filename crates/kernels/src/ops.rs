//! Fast CPU kernels for the operations where Candle's generic CPU path is slow: fused
//! linear + bias, GELU / SiLU, LayerNorm and scaled-dot-product attention.
//!
//! Each public function takes the fast path for contiguous f32 tensors on the CPU that do not
//! need gradients, and otherwise composes ordinary Candle operations (GPU, other dtypes,
//! training), which also serve as the reference the fast paths are tested against.
//!
//! The kernels' shared plumbing lives below this module (`crate::cpu`, `crate::simd` and
//! `numerics`), so that the submodules never import from this facade.

mod attention;
mod elementwise;
mod expand;
pub mod fused;
mod linear;
mod mlp;
mod narrow_heads;
mod norm;
mod numerics;
mod sana_attention;
#[cfg(test)]
mod tests;

pub use attention::{attention, packed_attention, packed_self_attention, rope_suffix};
pub use elementwise::{add, glu_silu, Unary};
pub use expand::expand;
pub use linear::{
    gemm_parallelism, linear, linear_activated, linear_cached, linear_residual,
    linear_residual_cached,
};
pub use mlp::{mlp_residual, MlpLinear};
pub use norm::{channel_affine, layer_norm, rms_norm};
pub use numerics::fast_exp;
pub use sana_attention::{sana_attention, sana_attention_reference};
