//! Tensors and layers on candle for pixel reinforcement learning.
//!
//! RAD's initialisation (orthogonal linear, delta-orthogonal conv), a LayerNorm
//! whose backward works, spatial softmax, MLPs, the tanh-squashed Gaussian,
//! Adam, gradient clipping, Polyak averaging between named parameter groups,
//! safetensors I/O, fast CPU convolution kernels, and the recurrent and
//! upsampling layers of a world model (GRU cell, transposed convolution, ELU). This crate knows nothing about RL loops or
//! environments.
//!
//! Every layer implements [`candle_core::Module`] and is built with
//! `Layer::new(&cfg, vb)`, parameters named through `vb.pp(..)`. Build layers
//! from a [`ParamGroup`]'s [`ParamGroup::vb`] to get seeded, reproducible
//! initial values.
#![warn(missing_docs)]

pub mod adam;
pub mod allocator;
pub mod attention_block;
pub mod conv2d;
pub mod conv_transpose2d;
pub mod error;
pub mod grad_clip;
pub mod gradcheck;
pub mod gru_cell;
pub mod init;
pub mod kernels;
pub mod layer_norm;
pub mod linear;
pub mod mlp;
pub mod params;
pub mod polyak;
pub mod scaled_residual;
pub mod spatial_attention;
pub mod spatial_softmax;
pub mod squashed_gaussian;
#[cfg(test)]
pub(crate) mod test_util;

pub use adam::{Adam, AdamConfig};
pub use attention_block::{
    attention_block, attention_block_flat, reference_attention_block, AttentionParams,
};
pub use conv2d::{forward_chain, Conv2d, Conv2dConfig};
pub use conv_transpose2d::{forward_transpose_chain, ConvTranspose2d, ConvTranspose2dConfig};
pub use error::{NnError, Result};
pub use grad_clip::clip_grad_norm;
pub use gru_cell::{GruCell, GruCellConfig};
pub use init::WeightInit;
pub use layer_norm::{LayerNorm, LayerNormConfig};
pub use linear::{Linear, LinearConfig};
pub use mlp::{elu, Activation, Mlp, MlpConfig};
pub use params::ParamGroup;
pub use polyak::{soft_update, soft_update_filtered, soft_update_prefix};
pub use scaled_residual::{reference_scaled_residual, scaled_residual};
pub use spatial_attention::{reference_softmax_product, softmax_product};
pub use spatial_softmax::{spatial_softmax, SpatialSoftmax};
pub use squashed_gaussian::{PolicySample, SquashedGaussian};
