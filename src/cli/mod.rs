//! Subcommands of the `unidwm` binary, one module per group.

pub mod world;
