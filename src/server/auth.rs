//! API keys (`--api-key`): required on inference, OIP and metadata routes, over HTTP as
//! `Authorization: Bearer <key>` or `x-api-key: <key>` and over gRPC as the same metadata.
//! Health probes stay open, and metrics unless `--metrics-auth`. Keys are compared in constant
//! time, so the time of a refusal says nothing about how much of a key matched.

use std::sync::Arc;

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, Request};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::{ApiError, ErrorKind};

pub use crate::proto::API_KEY_HEADER;

/// The accepted keys and what they guard.
#[derive(Clone, Default)]
pub struct ApiKeys {
    keys: Arc<Vec<Vec<u8>>>,
    metrics: bool,
}

/// Equality whose time depends on the lengths only, never on where the inputs differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl ApiKeys {
    /// `keys` from `--api-key` (each flag or comma-separated); `metrics`: `--metrics-auth`.
    pub fn new(keys: &[String], metrics: bool) -> Self {
        let keys: Vec<Vec<u8>> = keys
            .iter()
            .flat_map(|k| k.split(','))
            .map(str::trim)
            .filter(|k| !k.is_empty())
            .map(|k| k.as_bytes().to_vec())
            .collect();
        Self {
            keys: Arc::new(keys),
            metrics,
        }
    }

    pub fn enabled(&self) -> bool {
        !self.keys.is_empty()
    }

    /// Whether `path` needs a key: everything but the health probes, the API description, the
    /// page (its calls send the key) and (unless `--metrics-auth`) the metrics.
    pub fn guards(&self, path: &str) -> bool {
        let open = path.starts_with("/health/")
            || path.starts_with("/v2/health/")
            || path == "/openapi.json"
            || path == "/ui"
            || path == "/ui/drive"
            || (path == "/metrics" && !self.metrics);
        self.enabled() && !open
    }

    /// Checks the presented key (every accepted key is compared, so the time does not tell
    /// which one came close).
    fn accepts(&self, presented: Option<&str>) -> bool {
        let Some(presented) = presented else {
            return false;
        };
        self.keys.iter().fold(false, |ok, k| {
            constant_time_eq(k, presented.as_bytes()) | ok
        })
    }

    /// 401 unless `headers` carry an accepted key.
    pub fn check(
        &self,
        authorization: Option<&str>,
        api_key: Option<&str>,
    ) -> Result<(), ApiError> {
        let bearer = authorization.and_then(|v| {
            v.strip_prefix("Bearer ")
                .or_else(|| v.strip_prefix("bearer "))
                .map(str::trim)
        });
        if self.accepts(bearer.or(api_key)) {
            return Ok(());
        }
        Err(ApiError::new(
            ErrorKind::Unauthorized,
            Some("authorization"),
            "this server needs an API key: send `Authorization: Bearer <key>` or `x-api-key: <key>`",
        ))
    }

    fn check_headers(&self, headers: &HeaderMap) -> Result<(), ApiError> {
        let text = |name| {
            headers
                .get(name)
                .and_then(|v: &HeaderValue| v.to_str().ok())
        };
        self.check(text(header::AUTHORIZATION.as_str()), text(API_KEY_HEADER))
    }
}

/// The HTTP middleware.
pub async fn require_key(State(keys): State<ApiKeys>, req: Request<Body>, next: Next) -> Response {
    if keys.guards(req.uri().path()) {
        if let Err(e) = keys.check_headers(req.headers()) {
            let mut response = e.into_response();
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            return response;
        }
    }
    next.run(req).await
}

/// The gRPC interceptor of the guarded services.
pub fn grpc_interceptor(
    keys: ApiKeys,
) -> impl Fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone {
    move |req: tonic::Request<()>| {
        if keys.enabled() {
            let text = |name| req.metadata().get(name).and_then(|v| v.to_str().ok());
            keys.check(text("authorization"), text(API_KEY_HEADER))?;
        }
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_guard_all_but_probes_and_compare_whole() {
        let keys = ApiKeys::new(&["alpha, beta".to_string()], false);
        assert!(keys.guards("/v1/plan") && keys.guards("/v2/models/unidwm"));
        assert!(!keys.guards("/health/ready") && !keys.guards("/v2/health/live"));
        assert!(!keys.guards("/metrics"));
        assert!(ApiKeys::new(&["alpha".into()], true).guards("/metrics"));
        assert!(keys.check(Some("Bearer beta"), None).is_ok());
        assert!(keys.check(None, Some("alpha")).is_ok());
        for bad in [
            None,
            Some("Bearer alph"),
            Some("Bearer alphaa"),
            Some("alpha"),
        ] {
            let e = keys.check(bad, None).unwrap_err();
            assert_eq!(e.http_status().as_u16(), 401);
        }
        assert!(!ApiKeys::new(&[], false).guards("/v1/plan"));
    }
}
