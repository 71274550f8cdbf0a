//! Dreamer (Hafner et al. 2019, "Dream to Control: Learning Behaviors by
//! Latent Imagination"), the model-based baseline of the R-LAtte paper, on
//! candle and rlatte-nn.
//!
//! - [`rssm`]: the recurrent state-space model ([`Rssm`], [`LatentState`]);
//!   [`encoder`] and [`decoder`]: the 64×64 image encoder and decoder.
//! - [`actor`]: the tanh-Gaussian action model; [`distributions`]: KL with
//!   free nats, unit-variance log-likelihoods, the tanh-Gaussian density;
//!   [`lambda_return`]: λ-returns.
//! - [`agent`]: [`DreamerAgent`] (`act`, `train_step`: world model, actor
//!   and value losses at the same parameters, three clipped Adam steps).
//! - [`replay`]: [`EpisodeReplay`] of whole episodes and its file format.
//! - [`train`]: [`DreamerTrainer`], the loop over `dyn Env` with prefill,
//!   training every 1,000 env steps, evaluation and checkpoints;
//!   [`checkpoint`]: atomic checkpoint folders.
//!
//! The crate shares rlatte-sac's loop vocabulary (`StepCounter`, `Budget`,
//! `StopFlag`, `RngState`, atomic writes, episode and evaluation metrics)
//! and, like it, links neither MuJoCo nor OpenGL: environments come in
//! through rlatte-envs' `Env` trait.

pub mod actor;
pub mod agent;
pub mod checkpoint;
pub mod config;
pub mod decoder;
pub mod distributions;
pub mod encoder;
pub mod error;
pub mod lambda_return;
pub mod metrics;
pub mod replay;
pub mod rssm;
pub mod train;

pub use actor::Actor;
pub use agent::{ActState, DreamerAgent, WorldModel};
pub use checkpoint::{
    read_dreamer_checkpoint, write_dreamer_checkpoint, DreamerCheckpoint, DreamerCheckpointMeta,
    LoadedDreamerCheckpoint,
};
pub use config::{DreamerConfig, DreamerTrainConfig};
pub use error::{DreamerError, Result};
pub use metrics::TrainStepMetrics;
pub use replay::{Episode, EpisodeReplay, SequenceBatch};
pub use rssm::{LatentState, Rssm};
pub use train::{
    eval_episode, DreamerCheckpointKind, DreamerCheckpointSink, DreamerObserver, DreamerSummary,
    DreamerTrainer, DreamerTrainerState, NoopDreamerObserver, NoopDreamerSink,
};
