//! The probes and the metrics page: `/health/live`, `/health/ready` and `/metrics`. Their own
//! module, below both the router that serves them and the OpenAPI document that describes them.

use axum::extract::State;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};

use super::{oip_rest, wire, AppState};

/// 200 while the engine has not died (loading counts as live); 503 after, so an orchestrator
/// restarts the process.
#[utoipa::path(get, path = "/health/live", tag = "health",
    responses((status = 200, description = "Live", body = wire::ProbeJson),
              (status = 503, description = "The engine died", body = wire::ProbeJson)))]
pub async fn live(State(state): State<AppState>) -> Response {
    oip_rest::probe("live", state.live())
}

#[utoipa::path(get, path = "/health/ready", tag = "health",
    responses((status = 200, description = "Ready", body = wire::ProbeJson),
              (status = 503, description = "Loading or shutting down", body = wire::ProbeJson)))]
pub async fn ready(State(state): State<AppState>) -> Response {
    oip_rest::readiness(&state)
}

#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
pub async fn metrics_text(State(state): State<AppState>) -> Response {
    // A scrape sees the heap as it is now, not as the last upkeep found it.
    super::telemetry::record_heap();
    let mut response = state.metrics.render().into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4"),
    );
    response
}
