//! What runs a request, whatever transport brought it:
//!
//! - [`request`]: the request contract, one validated request type per task, built by one
//!   function from a transport-neutral raw request; [`input`] validates off the async threads.
//! - [`pipeline`]: the stages of a plan, a reconstruction and a prediction over a loaded world
//!   model, answering the plain data of [`answer`]; [`resample`]: its maps at the camera's size; [`reproject`]: predicted frames
//!   drawn from the newest camera frame; [`export`]: the encodings of its answers (PNG, PLY,
//!   raw tensors).
//! - [`engine`]: admission by cost, the bounded queue and the worker that owns the pipeline;
//!   [`scheduler`]: the requests in flight, advanced one stage at a time with the same stage of
//!   different requests batched; [`work`]: the unit they hand around; [`sessions`] and
//!   [`push`]: streaming sessions, one frame at a time; [`statistics`], [`metrics`], [`info`].
//! - [`error`]: why a request failed and whose fault that is. Transports map it to their
//!   statuses; nothing here names an HTTP or gRPC status.

pub mod answer;
pub mod engine;
pub mod error;
pub mod export;
pub mod info;
pub mod input;
pub mod metrics;
pub mod pipeline;
pub mod push;
pub mod reproject;
pub mod request;
pub mod resample;
mod scheduler;
pub mod sessions;
pub mod statistics;
pub mod work;
