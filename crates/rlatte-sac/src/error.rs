//! The error type of rlatte-sac.

use std::path::PathBuf;

/// Everything that can go wrong building, training, saving or loading SAC parts.
#[derive(Debug, thiserror::Error)]
pub enum SacError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A layer, optimizer or parameter-group operation failed (includes
    /// Polyak/checkpoint name mismatches).
    #[error("nn error: {0}")]
    Nn(#[from] rlatte_nn::NnError),
    /// Building or running the encoder failed.
    #[error("encoder error: {0}")]
    Encoder(#[from] rlatte_encoder::EncoderError),
    /// The environment failed.
    #[error("environment error: {0}")]
    Env(#[from] rlatte_envs::EnvError),
    /// Reading or writing a file failed.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file is not what it claims to be (wrong magic, version, shapes, or truncated).
    #[error("bad file {path}: {reason}")]
    BadFile {
        /// The file involved.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Data given to the replay buffer or agent has the wrong shape or order.
    #[error("invalid input: {0}")]
    Input(String),
    /// The replay buffer holds fewer valid transitions than asked for.
    #[error("replay buffer holds {have} valid transitions, need at least {need}")]
    NotEnoughData {
        /// Valid transitions stored.
        have: usize,
        /// Transitions needed.
        need: usize,
    },
    /// A loss or statistic became NaN or infinite.
    #[error("non-finite {quantity} = {value} at update {update}")]
    NonFinite {
        /// The update number (0-based count of updates done before this one).
        update: u64,
        /// Which quantity (e.g. `critic_loss`).
        quantity: &'static str,
        /// The offending value.
        value: f32,
    },
    /// Polyak averaging or checkpoint loading found parameter names that do not match.
    #[error("parameter mismatch: {0}")]
    ParamMismatch(String),
    /// The caller's checkpoint sink failed.
    #[error("checkpoint sink failed: {0}")]
    Sink(String),
}

/// Result alias of rlatte-sac.
pub type Result<T> = std::result::Result<T, SacError>;

impl SacError {
    /// Wrap an i/o error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SacError::Io {
            path: path.into(),
            source,
        }
    }
}
