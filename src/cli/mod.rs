//! Subcommands of the `unidwm` binary, one module per group.

pub mod eval;
pub mod kernels;
pub mod sim;
pub mod timing;
pub mod train;
pub mod world;
