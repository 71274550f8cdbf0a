//! The error type of rlatte-bc: bad configurations, datasets that do not fit
//! the policy, and failures inside candle or the dataset loader.

/// Everything that can go wrong configuring or running behaviour cloning.
#[derive(Debug, thiserror::Error)]
pub enum BcError {
    /// A configuration value is out of range; the message says which and why.
    #[error("invalid behaviour-cloning config: {0}")]
    Config(String),
    /// The dataset cannot be used: empty, too few episodes for the split, ...
    #[error("dataset unusable for behaviour cloning: {0}")]
    Dataset(String),
    /// The dataset's stacked frames do not fit the policy's encoder input.
    #[error(
        "dataset observations are [{data_channels}, {data_height}, {data_width}] but the \
         encoder takes [{enc_channels}, {enc_height}, {enc_width}] ({hint})"
    )]
    ObservationShape {
        /// Channels of one stacked dataset observation (3 × frames).
        data_channels: usize,
        /// Height of the dataset frames.
        data_height: usize,
        /// Width of the dataset frames.
        data_width: usize,
        /// Channels the encoder expects.
        enc_channels: usize,
        /// Height the encoder expects.
        enc_height: usize,
        /// Width the encoder expects.
        enc_width: usize,
        /// What to change.
        hint: &'static str,
    },
    /// The dataset's action dimension differs from the policy's.
    #[error("dataset actions have {data} dimensions but the policy outputs {policy}")]
    ActionDim {
        /// Action dimensions in the dataset.
        data: usize,
        /// Action dimensions of the policy.
        policy: usize,
    },
    /// A dataset action lies outside [-1, 1] or is not finite (index of the transition).
    #[error(
        "dataset action of transition {index} is {value}: actions must be finite and in [-1, 1]"
    )]
    ActionRange {
        /// Transition index.
        index: usize,
        /// The offending value.
        value: f32,
    },
    /// The loss or a metric became NaN or infinite.
    #[error("non-finite {what} at epoch {epoch} (lr {lr}); try a smaller learning rate")]
    NonFinite {
        /// Which quantity.
        what: &'static str,
        /// Epoch in which it happened.
        epoch: usize,
        /// Learning rate of the run.
        lr: f64,
    },
    /// Building the policy or the dataset failed outside this crate.
    #[error("{0}")]
    External(String),
    /// rlatte-sac failed: loading the replay file (truncated, wrong version,
    /// foreign file) or building the actor.
    #[error(transparent)]
    Sac(#[from] rlatte_sac::SacError),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// rlatte-nn failed (the optimiser).
    #[error(transparent)]
    Nn(#[from] rlatte_nn::NnError),
}

/// Result alias of this crate.
pub type Result<T, E = BcError> = std::result::Result<T, E>;
