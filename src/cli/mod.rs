//! Subcommands of the `unidwm` binary, one module per group.

pub mod closed_loop_eval;
pub mod drive;
pub mod drive_planners;
pub mod eval;
pub mod kernel_cache;
pub mod kernels;
pub mod sim;
pub mod timing;
pub mod train;
pub mod tune_planner;
pub mod world;
