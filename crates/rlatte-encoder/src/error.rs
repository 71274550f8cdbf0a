//! The error type of `rlatte-encoder`: invalid configurations or observation
//! shapes (caught when an encoder is built), and wrapped layer / candle errors.

/// Result alias used throughout `rlatte-encoder`.
pub type Result<T> = std::result::Result<T, EncoderError>;

/// Everything that can go wrong when building or running an encoder.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    /// A configuration field has an unusable value.
    #[error("invalid encoder config `{field}`: {reason}")]
    InvalidConfig {
        /// The offending field (e.g. `num_filters`, `obs_shape`).
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// An observation batch does not have the shape the encoder was built for.
    #[error(
        "observation shape {got:?} does not match the encoder's [B, {channels}, {height}, {width}]"
    )]
    ObsShape {
        /// Shape received.
        got: Vec<usize>,
        /// Expected channels.
        channels: usize,
        /// Expected height.
        height: usize,
        /// Expected width.
        width: usize,
    },
    /// Attention maps were asked of an encoder that has none (`pixel`).
    #[error("the {0} encoder has no attention maps")]
    NoAttention(&'static str),
    /// A layer of `rlatte-nn` failed.
    #[error(transparent)]
    Nn(#[from] rlatte_nn::NnError),
    /// A candle op failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

impl EncoderError {
    /// Shorthand for [`EncoderError::InvalidConfig`].
    pub fn config(field: &'static str, reason: impl Into<String>) -> Self {
        EncoderError::InvalidConfig {
            field,
            reason: reason.into(),
        }
    }
}
