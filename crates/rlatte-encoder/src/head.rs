//! [`EncoderHead`]: `Linear(D → feature_dim) → LayerNorm → optional tanh`, the
//! head shared by every encoder (parameters `fc.*`, `ln.*`).

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_nn::kernels::Kernels;
use rlatte_nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};

use crate::error::{EncoderError, Result};

/// The encoder head.
#[derive(Debug, Clone)]
pub struct EncoderHead {
    fc: Linear,
    ln: LayerNorm,
    tanh: bool,
    in_dim: usize,
    out_dim: usize,
}

impl EncoderHead {
    /// Build `fc` (orthogonal, zero bias; its product on `kernels`) and `ln`
    /// (ones, zeros) under `vb`.
    pub fn new(
        in_dim: usize,
        feature_dim: usize,
        tanh: bool,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        if feature_dim == 0 {
            return Err(EncoderError::config("feature_dim", "must be at least 1"));
        }
        let fc_cfg = LinearConfig {
            kernels,
            ..LinearConfig::new(in_dim, feature_dim)
        };
        let fc = Linear::new(&fc_cfg, vb.pp("fc"))?;
        let ln = LayerNorm::new(&LayerNormConfig::new(feature_dim), vb.pp("ln"))?;
        Ok(Self {
            fc,
            ln,
            tanh,
            in_dim,
            out_dim: feature_dim,
        })
    }

    /// Input width D.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output width (feature_dim).
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Whether tanh is applied last.
    pub fn tanh(&self) -> bool {
        self.tanh
    }
}

impl Module for EncoderHead {
    /// `[B, D] → [B, feature_dim]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = self.ln.forward(&self.fc.forward(x)?)?;
        if self.tanh {
            y.tanh()
        } else {
            Ok(y)
        }
    }
}
