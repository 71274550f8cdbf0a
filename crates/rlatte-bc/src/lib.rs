//! Offline behaviour cloning from a replay buffer with the R-LAtte and SAC-AE
//! encoders (the paper's Figure 4 and Appendix A).
//!
//! - [`config`]: [`BcConfig`], the architecture, augmentation, Adam, lr search, split and seeds.
//! - [`dataset`]: the [`BcDataset`] trait, the validation [`Split`], [`InMemoryDataset`];
//!   [`PixelShape`] is rlatte-encoder's, re-exported.
//! - [`loss`]: −log π(a|s) of RAD's squashed Gaussian at dataset actions, action MSE.
//! - [`policy`]: the [`BcPolicy`] trait the cloned actor implements, [`ClonedPolicy`].
//! - [`preprocess`]: shape checks; random and centre crops through rlatte-sac's augmentation.
//! - [`trainer`]: one run, a whole study, the [`BcObserver`] callbacks.
//! - [`sac`]: rlatte-sac's actor as a [`BcPolicy`] ([`sac::SacBcPolicy`]) and a saved replay file as a dataset ([`sac::ReplayDataset`]).
//! - [`synthetic`]: a dataset with a known expert, for tests and smoke runs.
//!
//! Nothing here logs, prints or writes files.

pub mod config;
pub mod dataset;
pub mod error;
pub mod loss;
pub mod policy;
pub mod preprocess;
pub mod sac;
pub mod synthetic;
pub mod trainer;

pub use config::{AdamConfig, BcArchitecture, BcConfig, ValidationSplit};
pub use dataset::{obs_len, BcDataset, InMemoryDataset, PixelShape, Split};
pub use error::{BcError, Result};
pub use policy::{BcPolicy, ClonedPolicy, GaussianHead};
pub use rlatte_sac::AugmentationKind;
pub use trainer::{
    check_compatible, evaluate, run_study, train_run, BcObserver, EpochMetrics, NoObserver, RunId,
    RunReport, StudyReport,
};
