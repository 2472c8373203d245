//! Why a request failed, whoever noticed it, and whose fault that is: the runtime's error type.
//! Transports map it to their statuses in one place each (the server's `error` module); the
//! runtime never names a status code.

use unidwm_core::error::Error;
use unidwm_core::refusal::{Refusal, RequestError};

/// What went wrong, which decides the status code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// The request cannot be read: undecodable image, malformed JSON, unknown command or format.
    BadRequest,
    /// The request is well-formed but the model cannot take it: frame count, sizes, ego values.
    Unprocessable,
    /// A body or message over the transport's limit.
    PayloadTooLarge,
    /// No or a wrong API key.
    Unauthorized,
    /// No such route, model or session.
    NotFound,
    /// The engine queue is full.
    QueueFull,
    Timeout,
    /// The request's body did not arrive in time.
    RequestTimeout,
    /// Loading, or shutting down.
    Unavailable,
    Internal,
}

impl ErrorKind {
    /// Whether the client caused it (and can fix it by sending something else), as opposed to
    /// the server's load or a fault of its own.
    pub fn is_client_error(self) -> bool {
        matches!(
            self,
            ErrorKind::BadRequest
                | ErrorKind::Unprocessable
                | ErrorKind::PayloadTooLarge
                | ErrorKind::Unauthorized
                | ErrorKind::NotFound
                | ErrorKind::RequestTimeout
        )
    }

    /// What the client is told of an error of this kind with this message. An internal
    /// fault's detail stays in the log: it may quote server internals (paths, panics), and the
    /// client can do nothing with it.
    pub fn public_message(self, message: &str) -> &str {
        if self == ErrorKind::Internal {
            INTERNAL_MESSAGE
        } else {
            message
        }
    }
}

/// The message of every internal fault as the client sees it.
pub const INTERNAL_MESSAGE: &str = "internal server error; the server log has the detail";

/// A failed request: its kind, the field at fault when there is one, and the message.
#[derive(Clone, Debug)]
pub struct RuntimeError {
    pub kind: ErrorKind,
    pub message: String,
    /// The request field at fault, when one is.
    pub field: Option<String>,
}

impl From<RequestError> for RuntimeError {
    fn from(e: RequestError) -> Self {
        let kind = match e.refusal {
            Refusal::Malformed => ErrorKind::BadRequest,
            Refusal::Unacceptable => ErrorKind::Unprocessable,
        };
        Self::new(kind, Some(&e.field), e.message)
    }
}

impl RuntimeError {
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

    /// A library error. Only the request contract's refusals are the client's; anything else
    /// that reaches a request (an invariant, a tensor failure, a file) is the server's fault,
    /// since every request passed the contract before the model saw it.
    pub fn from_library(e: Error) -> Self {
        match e {
            Error::Request(r) => r.into(),
            other => Self::internal(other.to_string()),
        }
    }

    /// What the client is told ([`ErrorKind::public_message`]).
    pub fn public_message(&self) -> &str {
        self.kind.public_message(&self.message)
    }
}

impl std::fmt::Display for RuntimeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.field {
            Some(field) => write!(f, "{field}: {}", self.message),
            None => f.write_str(&self.message),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contract_refusals_are_the_clients_and_everything_else_the_servers() {
        let e = RuntimeError::from_library(RequestError::malformed("frame", "frame 0: bad").into());
        assert_eq!(
            (e.kind, e.field.as_deref()),
            (ErrorKind::BadRequest, Some("frame"))
        );
        assert!(e.kind.is_client_error());
        for fault in [
            Error::config("m", "broken"),
            Error::internal("the trajectory DiT produced non-finite poses"),
            Error::invalid("a library argument"),
        ] {
            let e = RuntimeError::from_library(fault);
            assert_eq!(e.kind, ErrorKind::Internal);
            assert!(!e.kind.is_client_error());
            assert_eq!(
                e.public_message(),
                INTERNAL_MESSAGE,
                "the detail stays in the log"
            );
        }
        assert!(!ErrorKind::QueueFull.is_client_error());
    }
}
