//! UniDWM: a driving world model served on Candle.
//!
//! Layers: [`models`] (network definitions loaded from checkpoints), [`static_encoder`]
//! (frozen image encoders from Hugging Face folders), [`image_input`] (frame decoding and
//! preprocessing), [`checkpoint`] (strict safetensors loading) and [`ops`] (fast CPU kernels).

pub mod camera;
pub mod checkpoint;
pub mod domain;
pub mod embedded;
pub mod error;
pub mod eval;
pub mod export;
pub mod image_input;
pub mod memory;
pub mod models;
pub mod pipeline;
pub mod request;
// `#[macro_use]`: `with_best_simd!` from ops is used by the kernels in `conv`.
#[macro_use]
pub mod ops;
pub mod bf16;
pub mod conv;
pub mod rng;
pub mod server;
pub mod sim;
pub mod static_encoder;
pub mod train;
pub mod weights;

#[cfg(test)]
mod test_util;

pub use error::{Error, Result};
