//! The vocabulary every layer of UniDWM shares: the driving domain (ego status, commands,
//! poses), camera geometry, the deterministic random generator, the one error type and the
//! allocator setting. It knows no model, kernel or transport.

pub mod camera;
pub mod domain;
pub mod error;
pub mod large_blocks;
pub mod memory;
pub mod plan_guard;
pub mod refusal;
pub mod rng;

pub use error::{Error, Result};
