//! The error type of rlatte-dreamer.

use std::path::PathBuf;

/// Everything that can go wrong building, training, saving or loading Dreamer.
#[derive(Debug, thiserror::Error)]
pub enum DreamerError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A layer, optimizer or parameter-group operation failed.
    #[error("nn error: {0}")]
    Nn(#[from] rlatte_nn::NnError),
    /// A shared loop facility (atomic write, checkpoint helpers) failed with
    /// something other than an i/o error or a bad file (those become
    /// [`DreamerError::Io`] and [`DreamerError::BadFile`]).
    #[error("{0}")]
    Sac(#[source] rlatte_sac::SacError),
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
    /// A file is not what it claims to be (wrong magic, version, sizes, or truncated).
    #[error("bad file {path}: {reason}")]
    BadFile {
        /// The file involved.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("invalid Dreamer configuration: {0}")]
    Config(String),
    /// Data given to the replay or agent has the wrong shape.
    #[error("invalid input: {0}")]
    Input(String),
    /// The replay holds no episode long enough to cut a training sequence from.
    #[error(
        "the replay holds no episode of at least {need} observations (it holds {episodes} \
         episodes, the longest has {longest})"
    )]
    NotEnoughData {
        /// Observations a sequence needs.
        need: usize,
        /// Episodes stored.
        episodes: usize,
        /// Observations of the longest episode.
        longest: usize,
    },
    /// A loss became NaN or infinite.
    #[error("non-finite {quantity} = {value} at training step {step}")]
    NonFinite {
        /// The training step (0-based count of steps done before this one).
        step: u64,
        /// Which quantity (`model_loss`, `actor_loss`, `value_loss`).
        quantity: &'static str,
        /// The offending value.
        value: f32,
    },
}

/// Result alias of rlatte-dreamer.
pub type Result<T> = std::result::Result<T, DreamerError>;

impl From<rlatte_sac::SacError> for DreamerError {
    fn from(e: rlatte_sac::SacError) -> Self {
        match e {
            rlatte_sac::SacError::Io { path, source } => DreamerError::Io { path, source },
            rlatte_sac::SacError::BadFile { path, reason } => {
                DreamerError::BadFile { path, reason }
            }
            other => DreamerError::Sac(other),
        }
    }
}

impl DreamerError {
    /// Wrap an i/o error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DreamerError::Io {
            path: path.into(),
            source,
        }
    }
}
