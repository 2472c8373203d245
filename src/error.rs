//! The one error type of the library. Every variant renders as a single line that names the
//! thing at fault (a file, a tensor, a flag) and what is wrong with it, so the CLI and the
//! server can show it to users as is.

use std::path::{Path, PathBuf};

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
    /// A request or command-line argument that the model cannot accept.
    #[error("{0}")]
    InvalidInput(String),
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
}
