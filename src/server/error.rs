//! The server's error type and the one place that maps errors to HTTP and gRPC statuses.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use unidwm_core::error::Error;
use unidwm_core::refusal::RequestError;
pub use unidwm_runtime::error::{ErrorKind, RuntimeError, INTERNAL_MESSAGE};

/// The header (HTTP) and metadata key (gRPC) carrying a request's id.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// A failed request as a transport answers it: the runtime's error ([`RuntimeError`]) and the
/// request id it answers.
#[derive(Clone, Debug)]
pub struct ApiError {
    pub kind: ErrorKind,
    pub message: String,
    /// The request field at fault, when one is.
    pub field: Option<String>,
    pub request_id: Option<String>,
}

impl From<RuntimeError> for ApiError {
    fn from(e: RuntimeError) -> Self {
        Self {
            kind: e.kind,
            message: e.message,
            field: e.field,
            request_id: None,
        }
    }
}

impl From<RequestError> for ApiError {
    fn from(e: RequestError) -> Self {
        RuntimeError::from(e).into()
    }
}

impl ApiError {
    pub fn new(kind: ErrorKind, field: Option<&str>, message: impl Into<String>) -> Self {
        RuntimeError::new(kind, field, message).into()
    }

    pub fn bad_request(field: &str, message: impl Into<String>) -> Self {
        RuntimeError::bad_request(field, message).into()
    }

    pub fn unprocessable(field: &str, message: impl Into<String>) -> Self {
        RuntimeError::unprocessable(field, message).into()
    }

    pub fn internal(message: impl Into<String>) -> Self {
        RuntimeError::internal(message).into()
    }

    /// A library error: see [`RuntimeError::from_library`].
    pub fn from_library(e: Error) -> Self {
        RuntimeError::from_library(e).into()
    }

    /// The request id this error answers, for the client to quote.
    pub fn with_request_id(mut self, id: &str) -> Self {
        self.request_id = Some(id.to_string());
        self
    }

    pub fn http_status(&self) -> StatusCode {
        match self.kind {
            ErrorKind::BadRequest => StatusCode::BAD_REQUEST,
            ErrorKind::Unprocessable => StatusCode::UNPROCESSABLE_ENTITY,
            ErrorKind::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorKind::Unauthorized => StatusCode::UNAUTHORIZED,
            ErrorKind::NotFound => StatusCode::NOT_FOUND,
            ErrorKind::QueueFull => StatusCode::TOO_MANY_REQUESTS,
            ErrorKind::Timeout => StatusCode::GATEWAY_TIMEOUT,
            ErrorKind::RequestTimeout => StatusCode::REQUEST_TIMEOUT,
            ErrorKind::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ErrorKind::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn grpc_code(&self) -> tonic::Code {
        match self.kind {
            ErrorKind::BadRequest | ErrorKind::Unprocessable => tonic::Code::InvalidArgument,
            // What tonic itself answers for a message over its limit.
            ErrorKind::PayloadTooLarge => tonic::Code::OutOfRange,
            ErrorKind::Unauthorized => tonic::Code::Unauthenticated,
            ErrorKind::NotFound => tonic::Code::NotFound,
            ErrorKind::QueueFull => tonic::Code::ResourceExhausted,
            ErrorKind::Timeout | ErrorKind::RequestTimeout => tonic::Code::DeadlineExceeded,
            ErrorKind::Unavailable => tonic::Code::Unavailable,
            ErrorKind::Internal => tonic::Code::Internal,
        }
    }

    /// What the client is told ([`ErrorKind::public_message`]).
    pub fn public_message(&self) -> &str {
        self.kind.public_message(&self.message)
    }

    /// The JSON body: `{"error": "...", "field": "..." or null}`, plus `request_id` when known.
    pub fn body(&self) -> serde_json::Value {
        serde_json::to_value(super::wire::ErrorBody {
            error: self.public_message().to_string(),
            field: self.field.clone(),
            request_id: self.request_id.clone(),
        })
        .unwrap_or_default()
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.field {
            Some(field) => write!(f, "{field}: {}", self.message),
            None => f.write_str(&self.message),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.kind == ErrorKind::Internal {
            tracing::error!("{self}");
        }
        (self.http_status(), Json(self.body())).into_response()
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        if e.kind == ErrorKind::Internal {
            tracing::error!(request_id = e.request_id.as_deref().unwrap_or(""), "{e}");
        }
        let mut message = match (&e.field, e.kind) {
            (Some(field), kind) if kind != ErrorKind::Internal => {
                format!("{field}: {}", e.message)
            }
            _ => e.public_message().to_string(),
        };
        let mut status_metadata = tonic::metadata::MetadataMap::new();
        if let Some(id) = &e.request_id {
            message.push_str(&format!(" (request id {id})"));
            if let Ok(v) = id.parse() {
                status_metadata.insert(REQUEST_ID_HEADER, v);
            }
        }
        tonic::Status::with_metadata(e.grpc_code(), message, status_metadata)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contract_refusals_are_the_clients_and_everything_else_the_servers() {
        let e = ApiError::from_library(RequestError::malformed("frame", "frame 0: bad").into());
        assert_eq!(e.http_status(), StatusCode::BAD_REQUEST);
        assert_eq!(e.grpc_code(), tonic::Code::InvalidArgument);
        let e = ApiError::from_library(RequestError::unacceptable("ego", "ego: too many").into());
        assert_eq!(e.http_status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.body()["field"], "ego");
        for fault in [
            Error::config("m", "broken"),
            Error::internal("the trajectory DiT produced non-finite poses"),
            Error::invalid("a library argument"),
        ] {
            let e = ApiError::from_library(fault).with_request_id("r-1");
            assert_eq!(e.http_status(), StatusCode::INTERNAL_SERVER_ERROR);
            let body = e.body();
            assert!(body["field"].is_null());
            assert_eq!(
                body["error"], INTERNAL_MESSAGE,
                "the detail stays in the log"
            );
            assert_eq!(body["request_id"], "r-1");
            let status = tonic::Status::from(e);
            assert_eq!(status.code(), tonic::Code::Internal);
            assert!(status.message().contains("r-1"), "{}", status.message());
        }
    }

    #[test]
    fn overload_and_deadline_have_their_own_statuses() {
        let full = ApiError::new(ErrorKind::QueueFull, None, "full");
        assert_eq!(full.http_status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(full.grpc_code(), tonic::Code::ResourceExhausted);
        let late = ApiError::new(ErrorKind::Timeout, None, "late");
        assert_eq!(late.http_status(), StatusCode::GATEWAY_TIMEOUT);
        assert_eq!(late.grpc_code(), tonic::Code::DeadlineExceeded);
        let big = ApiError::new(ErrorKind::PayloadTooLarge, Some("body"), "big");
        assert_eq!(big.http_status(), StatusCode::PAYLOAD_TOO_LARGE);
        assert_eq!(big.grpc_code(), tonic::Code::OutOfRange);
    }
}
