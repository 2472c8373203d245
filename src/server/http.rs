//! The HTTP router: task endpoints, Open Inference Protocol REST, health, metrics and OpenAPI,
//! behind the middleware every request passes (request id, tracing, metrics, JSON errors,
//! panic catching, body limit, draining what a handler left unread).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use axum::body::Body;
use axum::extract::{DefaultBodyLimit, MatchedPath, State};
use axum::http::{header, HeaderValue, Request, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use http_body_util::BodyExt;
use serde_json::json;
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::request_id::{
    MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};
use tower_http::timeout::RequestBodyDeadlineLayer;
use tower_http::trace::{DefaultOnFailure, TraceLayer};

use super::error::{ApiError, ErrorKind};
use super::telemetry::{IN_FLIGHT, REQUESTS, REQUEST_SECONDS};
use super::{health, oip_rest, openapi, session_routes, tasks, triton, wire, AppState};
use unidwm_core::error::panic_message;

pub const REQUEST_ID: &str = super::error::REQUEST_ID_HEADER;

/// CORS for the named origins (`*` for any); no layer, so no `Access-Control-*` headers, when
/// none is named.
fn cors(origins: &[String]) -> Result<Option<CorsLayer>, String> {
    if origins.is_empty() {
        return Ok(None);
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        let values = origins
            .iter()
            .map(|o| HeaderValue::from_str(o).map_err(|_| format!("`{o}` is not an origin")))
            .collect::<Result<Vec<_>, _>>()?;
        AllowOrigin::list(values)
    };
    Ok(Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([
                axum::http::Method::GET,
                axum::http::Method::POST,
                axum::http::Method::DELETE,
            ])
            .allow_headers([
                header::CONTENT_TYPE,
                header::AUTHORIZATION,
                header::HeaderName::from_static(super::auth::API_KEY_HEADER),
                header::HeaderName::from_static(REQUEST_ID),
            ])
            .expose_headers([header::HeaderName::from_static(REQUEST_ID)]),
    ))
}

pub fn router(state: AppState, cors_origins: &[String]) -> Result<Router, String> {
    let limit = state.body_limit;
    let cors = cors(cors_origins)?;
    let router = Router::new()
        .route("/v1/plan", post(tasks::plan))
        .route("/v1/reconstruct", post(tasks::reconstruct))
        .route("/v1/predict", post(tasks::predict))
        .route("/v2/models/{name}/infer", post(oip_rest::infer_handler))
        .route(
            "/v2/models/{name}/versions/{version}/infer",
            post(oip_rest::infer_handler),
        )
        .route("/v1/sessions", post(session_routes::create))
        .route(
            "/v1/sessions/{id}",
            get(session_routes::describe).delete(session_routes::delete),
        )
        .route("/v1/sessions/{id}/frames", post(session_routes::push_frame))
        .route("/v1/drive", get(super::drive_route::drive))
        .route_layer(middleware::from_fn_with_state(state.clone(), refuse_when_draining))
        .route("/health/live", get(health::live))
        .route("/health/ready", get(health::ready))
        .route("/metrics", get(health::metrics_text))
        .route("/openapi.json", get(openapi::document))
        .route("/ui", get(super::ui::page))
        .route("/ui/drive", get(super::ui::drive_page))
        .route("/v2", get(oip_rest::server_metadata))
        .route("/v2/health/live", get(health::live))
        .route("/v2/health/ready", get(health::ready))
        .route("/v2/models/{name}", get(oip_rest::model_metadata))
        .route("/v2/models/{name}/ready", get(oip_rest::model_ready))
        .route(
            "/v2/models/{name}/versions/{version}",
            get(oip_rest::model_metadata),
        )
        .route(
            "/v2/models/{name}/versions/{version}/ready",
            get(oip_rest::model_ready),
        )
        .merge(triton::routes())
        .fallback(not_found)
        .layer(
            ServiceBuilder::new()
                .layer(SetRequestIdLayer::new(
                    header::HeaderName::from_static(REQUEST_ID),
                    CountingRequestId::default(),
                ))
                .layer(PropagateRequestIdLayer::new(header::HeaderName::from_static(REQUEST_ID)))
                .layer(TraceLayer::new_for_http().make_span_with(|req: &Request<Body>| {
                    let id = req
                        .headers()
                        .get(REQUEST_ID)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("");
                    // The path only: query strings may carry secrets.
                    tracing::info_span!("request", method = %req.method(), path = %req.uri().path(), request_id = %id)
                })
                // 503 while loading and 429 under load are expected; our 500s log themselves.
                .on_failure(DefaultOnFailure::new().level(tracing::Level::DEBUG)))
                .layer(middleware::from_fn(record_metrics))
                .layer(middleware::from_fn_with_state(limit, json_errors))
                .layer(middleware::from_fn(drain_unread_body))
                // Inside the drain: a refused request's body is still read off the connection.
                .layer(middleware::from_fn_with_state(
                    state.keys.clone(),
                    super::auth::require_key,
                ))
                .layer(middleware::from_fn_with_state(limit, refuse_oversized))
                .layer(CatchPanicLayer::custom(panic_response))
                .layer(DefaultBodyLimit::max(limit))
                .layer(RequestBodyLimitLayer::new(limit))
                // Innermost, so handlers see bodies with a deadline (the drain has its own).
                .layer(RequestBodyDeadlineLayer::new(state.body_timeout)),
        )
        .with_state(state);
    // Outermost, so that a browser's preflight is answered before any key is asked for.
    Ok(match cors {
        Some(cors) => router.layer(cors),
        None => router,
    })
}

/// Request ids for requests that come without one: process-unique, increasing.
#[derive(Clone, Default)]
struct CountingRequestId {
    next: std::sync::Arc<AtomicU64>,
}

impl MakeRequestId for CountingRequestId {
    fn make_request_id<B>(&mut self, _: &Request<B>) -> Option<RequestId> {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        HeaderValue::from_str(&format!("unidwm-{}-{n}", std::process::id()))
            .ok()
            .map(RequestId::new)
    }
}

async fn not_found(req: Request<Body>) -> ApiError {
    ApiError::new(
        ErrorKind::NotFound,
        Some("path"),
        format!("no endpoint {} {}", req.method(), req.uri().path()),
    )
}

/// While shutting down, inference requests are refused (accepted ones still finish).
async fn refuse_when_draining(
    State(state): State<AppState>,
    req: Request<Body>,
    next: Next,
) -> Response {
    if state.is_draining() {
        return ApiError::new(ErrorKind::Unavailable, None, "the server is shutting down")
            .into_response();
    }
    next.run(req).await
}

async fn record_metrics(req: Request<Body>, next: Next) -> Response {
    let endpoint = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let inference = req.method() == axum::http::Method::POST;
    let start = Instant::now();
    if inference {
        metrics::gauge!(IN_FLIGHT).increment(1.0);
    }
    // Decrements even when the client leaves and the handler future is dropped.
    struct InFlight(bool);
    impl Drop for InFlight {
        fn drop(&mut self) {
            if self.0 {
                metrics::gauge!(IN_FLIGHT).decrement(1.0);
            }
        }
    }
    let _guard = InFlight(inference);
    let response = next.run(req).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!(REQUESTS, "endpoint" => endpoint.clone(), "status" => status).increment(1);
    metrics::histogram!(REQUEST_SECONDS, "endpoint" => endpoint)
        .record(start.elapsed().as_secs_f64());
    response
}

/// How much of an unread body is read and discarded, at most, before the connection closes.
const DRAIN_CAP_BYTES: usize = 64 << 20;
const DRAIN_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Reads (and discards) whatever of the request body the handler left unread before the response
/// goes out, within a bound. A handler that refuses a request early (a bad query, an oversized
/// body, not ready) never reads the body; a server that answers and closes while the client is
/// still sending makes the client fail with a broken pipe before it ever reads the answer.
async fn drain_unread_body(req: Request<Body>, next: Next) -> Response {
    let (parts, body) = req.into_parts();
    let shared = std::sync::Arc::new(tokio::sync::Mutex::new(body));
    let data = futures_util::stream::unfold(shared.clone(), |body| async move {
        loop {
            let frame = body.lock().await.frame().await;
            match frame? {
                Ok(frame) => {
                    if let Ok(data) = frame.into_data() {
                        return Some((Ok(data), body));
                    }
                }
                Err(e) => return Some((Err(e), body)),
            }
        }
    });
    let mut response = next
        .run(Request::from_parts(parts, Body::from_stream(data)))
        .await;
    let mut body = shared.lock().await;
    let deadline = tokio::time::Instant::now() + DRAIN_TIMEOUT;
    let mut drained = 0usize;
    let ended = loop {
        if drained > DRAIN_CAP_BYTES {
            break false;
        }
        match tokio::time::timeout_at(deadline, body.frame()).await {
            Ok(Some(Ok(frame))) => drained += frame.data_ref().map_or(0, |d| d.len()),
            Ok(None) => break true,
            Ok(Some(Err(_))) | Err(_) => break false,
        }
    };
    if !ended {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
}

/// Refuses a body whose declared length is over the limit with 413 before reading any of it
/// ([`drain_unread_body`] then reads it off the connection).
async fn refuse_oversized(State(limit): State<usize>, req: Request<Body>, next: Next) -> Response {
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    if declared.is_none_or(|n| n <= limit) {
        return next.run(req).await;
    }
    tasks::too_large(limit).into_response()
}

/// Largest error body that gets the request id added (ours are far smaller).
const ERROR_BODY_CAP: usize = 64 << 10;

/// Every error answer is JSON with the request id: errors produced outside our handlers (the
/// body limit layer) get the same body as ours, and each body names its request, so a client
/// can quote it and an operator find its log lines.
async fn json_errors(State(limit): State<usize>, req: Request<Body>, next: Next) -> Response {
    let id = req.headers().get(REQUEST_ID).cloned();
    let response = next.run(req).await;
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    let status = response.status();
    let response = if status == StatusCode::PAYLOAD_TOO_LARGE && !is_json {
        tasks::too_large(limit).into_response()
    } else if (status.is_client_error() || status.is_server_error()) && !is_json {
        json_body_for(response)
    } else if status.is_client_error() || status.is_server_error() {
        response
    } else {
        return response;
    };
    let Some(id) = id.and_then(|v| v.to_str().ok().map(str::to_string)) else {
        return response;
    };
    let (mut parts, body) = response.into_parts();
    let Ok(bytes) = axum::body::to_bytes(body, ERROR_BODY_CAP).await else {
        return (
            parts.status,
            Json(json!({"error": "internal server error", "request_id": id})),
        )
            .into_response();
    };
    match serde_json::from_slice::<serde_json::Value>(&bytes) {
        Ok(mut v) if v.is_object() => {
            v["request_id"] = id.into();
            let body = serde_json::to_vec(&v).unwrap_or_else(|_| bytes.to_vec());
            parts.headers.remove(header::CONTENT_LENGTH);
            Response::from_parts(parts, Body::from(body))
        }
        _ => Response::from_parts(parts, Body::from(bytes)),
    }
}

/// An error answered outside our handlers (axum's 405 for a wrong method, an extractor's
/// refusal) with the same JSON body as ours, naming the status; its headers (axum adds
/// `Allow` to a 405) stay.
fn json_body_for(response: Response) -> Response {
    let (mut parts, _) = response.into_parts();
    let error = parts
        .status
        .canonical_reason()
        .unwrap_or("error")
        .to_lowercase();
    let body = serde_json::to_vec(&wire::ErrorBody {
        error,
        field: None,
        request_id: None,
    })
    .unwrap_or_default();
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    Response::from_parts(parts, Body::from(body))
}

/// A handler panic answers 500 with the generic message; the panic text goes to the log.
fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    tracing::error!(
        "a request handler panicked: {}",
        panic_message(panic.as_ref())
    );
    ApiError::internal("a request handler panicked").into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tower::ServiceExt;

    #[tokio::test]
    async fn a_panicking_handler_answers_500_json() {
        async fn boom() -> &'static str {
            panic!("boom")
        }
        let app: Router = Router::new()
            .route("/boom", get(boom))
            .layer(CatchPanicLayer::custom(panic_response));
        let response = app
            .oneshot(Request::get("/boom").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::INTERNAL_SERVER_ERROR);
        let body = axum::body::to_bytes(response.into_body(), 1 << 16)
            .await
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert!(
            !v.to_string().contains("boom"),
            "the panic text stays in the log: {v}"
        );
        assert_eq!(v["error"], super::super::error::INTERNAL_MESSAGE);
    }

    #[tokio::test]
    async fn a_wrong_method_answers_405_with_the_json_error_body() {
        async fn plan() -> &'static str {
            "planned"
        }
        let app: Router = Router::new()
            .route("/v1/plan", post(plan))
            .layer(middleware::from_fn_with_state(1024usize, json_errors));
        let request = Request::get("/v1/plan")
            .header(REQUEST_ID, "r-7")
            .body(Body::empty())
            .unwrap();
        let response = app.oneshot(request).await.unwrap();
        assert_eq!(response.status(), StatusCode::METHOD_NOT_ALLOWED);
        assert!(response.headers().contains_key(header::ALLOW));
        assert_eq!(response.headers()[header::CONTENT_TYPE], "application/json");
        let body = axum::body::to_bytes(response.into_body(), 1 << 16)
            .await
            .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(v["error"], "method not allowed", "{v}");
        assert!(v["field"].is_null());
        assert_eq!(v["request_id"], "r-7");
    }
}
