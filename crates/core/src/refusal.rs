//! A request refused by the request contract: the client's mistake, naming the field at fault.
//! It lives here, below the models, because every layer's error type can carry one, and the
//! image decoder that refuses a frame sits below the contract that builds the request.

/// Characters of a user's input quoted back in an error message.
const QUOTE_CHARS: usize = 100;

/// Dimensions of a client's shape quoted back in an error message.
const QUOTE_DIMS: usize = 8;

/// Whose mistake a refused request is, which decides its status (400 or 422).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// The request cannot be read: an undecodable image, malformed JSON, an unknown command.
    Malformed,
    /// The request reads fine but the model cannot take it: frame count, sizes, ranges.
    Unacceptable,
}

/// A request the contract refuses, naming the field at fault.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct RequestError {
    pub refusal: Refusal,
    pub field: String,
    pub message: String,
}

impl RequestError {
    pub fn malformed(field: &str, message: impl Into<String>) -> Self {
        Self {
            refusal: Refusal::Malformed,
            field: field.to_string(),
            message: message.into(),
        }
    }

    pub fn unacceptable(field: &str, message: impl Into<String>) -> Self {
        Self {
            refusal: Refusal::Unacceptable,
            field: field.to_string(),
            message: message.into(),
        }
    }
}

/// At most [`QUOTE_CHARS`] characters of user input, for error messages.
pub fn quote(text: &str) -> String {
    let mut s: String = text.chars().take(QUOTE_CHARS).collect();
    if s.len() < text.len() {
        s.push_str("...");
    }
    s
}

/// A client's shape for an error message: its first [`QUOTE_DIMS`] dimensions, and how many
/// there are in all when that is more (a shape is as long as the client makes it).
pub fn quote_shape<T: std::fmt::Debug>(shape: &[T]) -> String {
    let shown: Vec<String> = shape
        .iter()
        .take(QUOTE_DIMS)
        .map(|d| format!("{d:?}"))
        .collect();
    if shape.len() > QUOTE_DIMS {
        format!("[{}, ... ({} dimensions)]", shown.join(", "), shape.len())
    } else {
        format!("[{}]", shown.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_input_is_quoted_by_its_prefix() {
        assert_eq!(quote("abc"), "abc");
        assert_eq!(quote(&"x".repeat(500)).len(), QUOTE_CHARS + 3);
        assert_eq!(quote_shape(&[1, 2, 3]), "[1, 2, 3]");
        let long: Vec<i64> = (0..10_000).collect();
        assert_eq!(
            quote_shape(&long),
            "[0, 1, 2, 3, 4, 5, 6, 7, ... (10000 dimensions)]"
        );
    }
}
