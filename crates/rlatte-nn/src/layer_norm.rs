//! [`LayerNorm`] over the last dimension, built from differentiable candle ops
//! (candle's fused `layer_norm` records no backward, so it would silently stop
//! gradients: see the project's candle-pitfalls notes).

use candle_core::{Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::init;

/// Configuration of a [`LayerNorm`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LayerNormConfig {
    /// Size of the normalised (last) dimension.
    pub dim: usize,
    /// Added to the variance before the square root (torch's default 1e-5).
    pub eps: f64,
    /// Learnable scale (init 1) and shift (init 0).
    pub affine: bool,
}

impl Default for LayerNormConfig {
    fn default() -> Self {
        Self {
            dim: 1,
            eps: 1e-5,
            affine: true,
        }
    }
}

impl LayerNormConfig {
    /// An affine LayerNorm over `dim` features with eps 1e-5.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            ..Self::default()
        }
    }
}

/// `y = (x − mean) / sqrt(var + eps) · weight + bias` over the last dimension,
/// with the biased variance (as torch). Parameters `weight`, `bias`: `[dim]`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Option<Tensor>,
    bias: Option<Tensor>,
    cfg: LayerNormConfig,
}

impl LayerNorm {
    /// Build (or reuse from `vb`) `weight` (ones) and `bias` (zeros).
    pub fn new(cfg: &LayerNormConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.dim == 0 {
            return Err(NnError::config("dim", "LayerNorm over zero features"));
        }
        if !(cfg.eps > 0.0) {
            return Err(NnError::config("eps", format!("must be positive, got {}", cfg.eps)));
        }
        let (weight, bias) = if cfg.affine {
            (
                Some(init::constant(&vb, &[cfg.dim], "weight", 1.0)?),
                Some(init::zeros(&vb, &[cfg.dim], "bias")?),
            )
        } else {
            (None, None)
        };
        Ok(Self { weight, bias, cfg: *cfg })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let last = x.dim(D::Minus1)?;
        if last != self.cfg.dim {
            candle_core::bail!("LayerNorm over {} features got last dim {last}", self.cfg.dim)
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(var + self.cfg.eps)?.sqrt()?)?;
        match (&self.weight, &self.bias) {
            (Some(w), Some(b)) => y.broadcast_mul(w)?.broadcast_add(b),
            _ => Ok(y),
        }
    }
}
