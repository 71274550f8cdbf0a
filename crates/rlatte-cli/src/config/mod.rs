//! The experiment configuration: composed of each crate's own config, layered from RON files and flags.
pub mod layers;
