//! DeepMind Control Suite tasks in Rust over MuJoCo, with headless pixels.
//!
//! The [`Env`] trait, its spec and time steps, the wrappers and the reward
//! helpers need no MuJoCo; the tasks themselves live behind the default-on
//! `mujoco` feature.
#![warn(missing_docs)]

#[cfg(feature = "mujoco")]
pub mod dmc;
pub mod env;
pub mod episode;
pub mod error;
pub mod frame_stacker;
#[cfg(feature = "mujoco")]
pub mod render;
pub mod rewards;
pub mod state;
pub mod task;
pub mod trajectory;
pub mod wrappers;

pub use env::{Env, EnvSpec, Observation, PixelShape, TimeStep, FRAME_CHANNELS};
pub use episode::{run_episode, Episode, EpisodeSummary, Observe, PolicyObs};
pub use error::EnvError;
pub use frame_stacker::FrameStacker;
pub use state::{ModelValues, PhysicsState};
pub use task::Task;

#[cfg(feature = "mujoco")]
pub use dmc::{DmcConfig, DmcEnv};
