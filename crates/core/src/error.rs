//! The one error type of the library. Every variant renders as a single line that names the
//! thing at fault (a file, a tensor, a flag) and what is wrong with it, so the CLI and the
//! server can show it to users as is.

use std::path::{Path, PathBuf};

use crate::domain::UnknownCommand;
use crate::refusal::RequestError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An input image could not be decoded.
    #[error("{name}: not a decodable PNG or JPEG image ({message})")]
    Image { name: String, message: String },
    /// A model folder's configuration is missing, malformed or unsupported.
    #[error("{}: {message}", path.display())]
    Config { path: PathBuf, message: String },
    /// A checkpoint does not match the model it is loaded into. Lists every problem at once.
    #[error("{}: {}", path.display(), problems.join("; "))]
    Checkpoint {
        path: PathBuf,
        problems: Vec<String>,
    },
    /// A request refused by the request contract (`unidwm_runtime::request`): the client's mistake.
    #[error(transparent)]
    Request(#[from] RequestError),
    /// A command-line argument or library call the caller got wrong (a flag, a preset name, an
    /// encoder input size). Requests never reach these: they are checked by the contract first.
    #[error("{0}")]
    InvalidInput(String),
    /// An invariant of our own broken (components that disagree, a non-finite model output):
    /// a bug or a broken model, never the client's mistake.
    #[error("{0}")]
    Internal(String),
    /// A failure inside the tensor library: a bug on our side, not the user's.
    #[error("tensor computation failed: {0}")]
    Tensor(#[from] candle_core::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub fn config(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Config {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    pub fn invalid(message: impl Into<String>) -> Self {
        Error::InvalidInput(message.into())
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Error::Internal(message.into())
    }
}

impl From<UnknownCommand> for Error {
    fn from(e: UnknownCommand) -> Self {
        Error::InvalidInput(e.to_string())
    }
}

/// The message of a caught panic (`panic!` with a literal or a formatted string).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> &str {
    payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("unknown panic")
}
