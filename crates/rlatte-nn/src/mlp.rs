//! [`Mlp`]: a stack of [`Linear`] layers with ReLU between them (none after the
//! last), as RAD's actor and Q networks use.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::linear::{Linear, LinearConfig};

/// Configuration of an [`Mlp`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    /// Input features.
    pub input_dim: usize,
    /// Widths of the hidden layers, in order (RAD: `[1024, 1024]`).
    pub hidden_dims: Vec<usize>,
    /// Output features.
    pub output_dim: usize,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            input_dim: 50,
            hidden_dims: vec![1024, 1024],
            output_dim: 1,
        }
    }
}

/// `Linear → ReLU → … → Linear`; layer `i` is named `fc{i}` under the builder.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Build (or reuse from `vb`) the layers `fc0`, `fc1`, ….
    pub fn new(cfg: &MlpConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.input_dim == 0 {
            return Err(NnError::config("input_dim", "must be at least 1"));
        }
        if cfg.output_dim == 0 {
            return Err(NnError::config("output_dim", "must be at least 1"));
        }
        if cfg.hidden_dims.contains(&0) {
            return Err(NnError::config("hidden_dims", "hidden layers must have at least one unit"));
        }
        let mut dims = vec![cfg.input_dim];
        dims.extend_from_slice(&cfg.hidden_dims);
        dims.push(cfg.output_dim);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| Linear::new(&LinearConfig::new(d[0], d[1]), vb.pp(format!("fc{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// The layers in order.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.layers.len();
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < n {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}
