//! The error type of `rlatte-nn`: bad shapes, missing or mismatched parameters,
//! I/O and wrapped candle errors.

use std::path::PathBuf;

/// Result alias used throughout `rlatte-nn`.
pub type Result<T> = std::result::Result<T, NnError>;

/// Everything that can go wrong in `rlatte-nn`.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// An error raised by candle (shape mismatch inside an op, device, dtype, ...).
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A configuration value is invalid (for example zero units or a negative gain).
    #[error("invalid config `{field}`: {reason}")]
    InvalidConfig {
        /// The offending field.
        field: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// A tensor handed to a function has the wrong shape.
    #[error("shape mismatch for `{what}`: expected {expected}, got {got:?}")]
    Shape {
        /// What the tensor is.
        what: String,
        /// The expected shape, in words.
        expected: String,
        /// The shape received.
        got: Vec<usize>,
    },
    /// Two parameter sets (Polyak pairing, checkpoint load) do not hold the same names.
    #[error("parameter names differ: missing {missing:?}, unexpected {unexpected:?}")]
    NameMismatch {
        /// Names expected but absent.
        missing: Vec<String>,
        /// Names present but not expected.
        unexpected: Vec<String>,
    },
    /// A named parameter has a different shape in the two sets.
    #[error("parameter `{name}` has shape {expected:?} here but {got:?} in the other set")]
    ParamShape {
        /// Parameter name.
        name: String,
        /// Its shape in the receiving set.
        expected: Vec<usize>,
        /// Its shape in the other set or file.
        got: Vec<usize>,
    },
    /// Reading or writing a file failed.
    #[error("i/o on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

impl NnError {
    /// Shorthand for [`NnError::InvalidConfig`].
    pub fn config(field: &'static str, reason: impl Into<String>) -> Self {
        NnError::InvalidConfig {
            field,
            reason: reason.into(),
        }
    }
}
