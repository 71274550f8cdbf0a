//! Tensors and layers on candle for pixel reinforcement learning.
//!
//! RAD's initialisation (orthogonal linear, delta-orthogonal conv), a LayerNorm
//! whose backward works, spatial softmax, MLPs, the tanh-squashed Gaussian,
//! Adam, Polyak averaging between named parameter groups, safetensors I/O, and
//! fast CPU convolution kernels. This crate knows nothing about RL loops or
//! environments.
#![warn(missing_docs)]

pub mod kernels;
