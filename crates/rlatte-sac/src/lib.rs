//! Soft actor-critic from pixels and from state: agent, replay that stores each
//! frame once, augmentations, training loop, checkpoints.

pub mod augment;
pub mod error;
pub mod fileio;
pub mod replay;

pub use augment::{Augmentation, BatchShape};
pub use error::{Result, SacError};
pub use replay::{ReplayBuffer, ReplayConfig, ReplayLayout, SampleBuffers};
