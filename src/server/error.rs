//! The server's error type and the one place that maps errors to HTTP and gRPC statuses.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::error::Error;

/// What went wrong, which decides the status code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// The request cannot be read: undecodable image, malformed JSON, unknown command or format.
    BadRequest,
    /// The request is well-formed but the model cannot take it: frame count, sizes, ego values.
    Unprocessable,
    PayloadTooLarge,
    NotFound,
    /// The engine queue is full.
    QueueFull,
    Timeout,
    /// Loading, or shutting down.
    Unavailable,
    Internal,
}

#[derive(Clone, Debug)]
pub struct ApiError {
    pub kind: ErrorKind,
    pub message: String,
    /// The request field at fault, when one is.
    pub field: Option<String>,
}

impl ApiError {
    pub fn new(kind: ErrorKind, field: Option<&str>, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
            field: field.map(str::to_string),
        }
    }

    pub fn bad_request(field: &str, message: impl Into<String>) -> Self {
        Self::new(ErrorKind::BadRequest, Some(field), message)
    }

    pub fn unprocessable(field: &str, message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unprocessable, Some(field), message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Internal, None, message)
    }

    /// A library error about a request field (`None` when it is not about one).
    pub fn from_library(e: Error, field: Option<&str>) -> Self {
        let kind = match &e {
            Error::Image { .. } => ErrorKind::BadRequest,
            Error::InvalidInput(_) => ErrorKind::Unprocessable,
            Error::Io { .. }
            | Error::Config { .. }
            | Error::Checkpoint { .. }
            | Error::Tensor(_) => ErrorKind::Internal,
        };
        Self::new(kind, field, e.to_string())
    }

    pub fn http_status(&self) -> StatusCode {
        match self.kind {
            ErrorKind::BadRequest => StatusCode::BAD_REQUEST,
            ErrorKind::Unprocessable => StatusCode::UNPROCESSABLE_ENTITY,
            ErrorKind::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorKind::NotFound => StatusCode::NOT_FOUND,
            ErrorKind::QueueFull => StatusCode::TOO_MANY_REQUESTS,
            ErrorKind::Timeout => StatusCode::GATEWAY_TIMEOUT,
            ErrorKind::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ErrorKind::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn grpc_code(&self) -> tonic::Code {
        match self.kind {
            ErrorKind::BadRequest | ErrorKind::Unprocessable => tonic::Code::InvalidArgument,
            // What tonic itself answers for a message over its limit.
            ErrorKind::PayloadTooLarge => tonic::Code::OutOfRange,
            ErrorKind::NotFound => tonic::Code::NotFound,
            ErrorKind::QueueFull => tonic::Code::ResourceExhausted,
            ErrorKind::Timeout => tonic::Code::DeadlineExceeded,
            ErrorKind::Unavailable => tonic::Code::Unavailable,
            ErrorKind::Internal => tonic::Code::Internal,
        }
    }

    /// The JSON body: `{"error": "...", "field": "..." or null}`.
    pub fn body(&self) -> serde_json::Value {
        serde_json::json!({"error": self.message, "field": self.field})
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
            tracing::error!("{e}");
        }
        tonic::Status::new(e.grpc_code(), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_errors_map_to_client_or_server_statuses() {
        let image = Error::Image {
            name: "frame 0".into(),
            message: "bad".into(),
        };
        let e = ApiError::from_library(image, Some("frame"));
        assert_eq!(e.http_status(), StatusCode::BAD_REQUEST);
        assert_eq!(e.grpc_code(), tonic::Code::InvalidArgument);
        let e = ApiError::from_library(Error::invalid("ego: too many"), Some("ego"));
        assert_eq!(e.http_status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.body()["field"], "ego");
        let e = ApiError::from_library(Error::config("m", "broken"), None);
        assert_eq!(e.http_status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert!(e.body()["field"].is_null());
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
