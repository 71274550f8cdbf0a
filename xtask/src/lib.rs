//! `cargo xtask`, the workspace's front door, as a library so its set-up
//! logic can be tested with fake wheels: [`setup::Setup`] takes a
//! [`fetch::Fetcher`] and a [`gl::SystemPackages`].
//!
//! Deliberately light: no candle, no MuJoCo (it is what installs MuJoCo).

pub mod commands;
pub mod error;
pub mod fetch;
pub mod fsutil;
pub mod gl;
pub mod hash;
pub mod layout;
pub mod manifest;
pub mod setup;
pub mod wheel;

pub use error::SetupError;
