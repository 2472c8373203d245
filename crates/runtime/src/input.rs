//! Requests into the contract: every transport maps its wire format to a
//! [`RawRequest`](crate::request::RawRequest) and validates it here, on the blocking pool
//! (frame decoding is CPU work: off the async threads and off the engine).

use std::time::Instant;

use crate::error::RuntimeError;
use crate::metrics::STAGE_SECONDS;
use crate::request::{validate, ModelLimits, RawRequest, TaskInput};

/// The validated request of task `T`, or the contract's refusal.
pub async fn validated<T: TaskInput>(
    raw: RawRequest,
    limits: ModelLimits,
) -> Result<T, RuntimeError> {
    let start = Instant::now();
    let request = tokio::task::spawn_blocking(move || validate::<T>(raw, &limits))
        .await
        .map_err(|e| RuntimeError::internal(format!("request validation failed: {e}")))??;
    metrics::histogram!(STAGE_SECONDS, "stage" => "decode").record(start.elapsed().as_secs_f64());
    Ok(request)
}
