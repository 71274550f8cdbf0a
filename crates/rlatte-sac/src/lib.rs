//! Soft actor-critic from pixels and from state: agent, replay that stores each
//! frame once, augmentations, training loop, checkpoints.
//!
//! - [`replay`]: [`ReplayBuffer`] (frames stored once, stacks rebuilt at
//!   sampling, versioned file format also used as the behaviour-cloning dataset).
//! - [`augment`]: [`Augmentation`] (none, RAD crop, DrQ shift) on u8 batches.
//! - [`agent`]: [`SacAgent`] (`act`, `update`), with [`actor`] and [`critic`].
//! - [`train`]: [`Trainer`] (the loop over `dyn Env`), [`TrainObserver`],
//!   [`CheckpointSink`], [`StepCounter`].
//! - [`checkpoint`]: checkpoint folders written atomically.

pub mod actor;
pub mod agent;
pub mod augment;
pub mod checkpoint;
pub mod checkpoint_files;
pub mod config;
pub mod critic;
pub mod error;
pub mod fileio;
pub mod metrics;
pub mod replay;
pub mod rng;
pub mod train;

pub use agent::{AgentMeta, AgentObsSpec, Batch, ObsRef, SacAgent};
pub use augment::{Augmentation, AugmentationKind, BatchShape};
pub use checkpoint::{
    Checkpoint, CheckpointKind, CheckpointMeta, DirCheckpointSink, FailureReport, LoadedCheckpoint,
};
pub use config::{
    AugmentedCopies, ConfigIssue, ObservationConfig, PixelObservationConfig, SacConfig,
    TargetEntropy, TrainConfig,
};
pub use error::{Result, SacError};
pub use metrics::{EpisodeMetrics, EvalMetrics, UpdateMetrics};
pub use replay::{ReplayBuffer, ReplayConfig, ReplayLayout, SampleBuffers};
pub use rng::{mix_seed, RngState};
pub use train::{
    Budget, CheckpointSink, NoopObserver, StepCounter, StopFlag, TrainObserver, TrainSummary,
    Trainer, TrainerState,
};
