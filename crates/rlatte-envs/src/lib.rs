//! DeepMind Control Suite tasks in Rust over MuJoCo, with headless pixels.
//!
//! The [`Env`] trait, its spec and time steps, the wrappers and the reward
//! helpers need no MuJoCo; the tasks themselves live behind the default-on
//! `mujoco` feature.
#![warn(missing_docs)]

pub mod env;
pub mod error;

pub use env::{Env, EnvSpec, Observation, PixelShape, TimeStep};
pub use error::EnvError;
