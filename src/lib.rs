//! UniDWM: a driving world model served on Candle.
//!
//! This package is the top of the workspace: the server ([`server`]: HTTP, gRPC, the Open
//! Inference Protocol, the UI), the wire protocol ([`proto`]), the model as a closed-loop
//! planner ([`drive`]) and the embedded default model ([`embedded`]); the command line
//! is its binary. The layers below are crates of their own (see `docs/architecture.md`):
//! `unidwm-core` (the shared vocabulary), `unidwm-kernels` (CPU kernels), `unidwm-models` (the
//! networks), `unidwm-runtime` (the request contract, pipeline, scheduler and sessions), and
//! beside them `unidwm-sim`, `unidwm-train` and `unidwm-eval`.
//!
//! The re-exports below keep one path per layer for the integration tests, examples and fuzz
//! targets (`unidwm::models::dinov3`, `unidwm::request`, ...); code inside the workspace names
//! the crates themselves.

pub mod drive;
pub mod embedded;
pub mod proto;
pub mod server;

pub use unidwm_core::{camera, domain, error, memory, rng};
pub use unidwm_core::{Error, Result};
pub use unidwm_eval as eval;
pub use unidwm_kernels::{bf16, conv, int8, ops, precision, selection};
pub use unidwm_models as models;
pub use unidwm_models::{checkpoint, image_input, static_encoder, weights};
pub use unidwm_runtime::{export, pipeline, request};
pub use unidwm_sim as sim;
pub use unidwm_train as train;
