//! [`LayerNorm`] over the last dimension, built from differentiable candle ops
//! (candle's fused `layer_norm` records no backward, so it would silently stop
//! gradients; this file's finite-difference test checks the ones we get).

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
        if cfg.eps.is_nan() || cfg.eps <= 0.0 {
            return Err(NnError::config(
                "eps",
                format!("must be positive, got {}", cfg.eps),
            ));
        }
        let (weight, bias) = if cfg.affine {
            (
                Some(init::constant(&vb, &[cfg.dim], "weight", 1.0)?),
                Some(init::zeros(&vb, &[cfg.dim], "bias")?),
            )
        } else {
            (None, None)
        };
        Ok(Self {
            weight,
            bias,
            cfg: *cfg,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let last = x.dim(D::Minus1)?;
        if last != self.cfg.dim {
            candle_core::bail!(
                "LayerNorm over {} features got last dim {last}",
                self.cfg.dim
            )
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use crate::params::ParamGroup;
    use crate::test_util::randn;
    use candle_core::{DType, Device, Var};

    #[test]
    fn matches_the_fused_forward_and_normalises() {
        let dev = Device::Cpu;
        let g = ParamGroup::new(0, &dev);
        let ln = LayerNorm::new(&LayerNormConfig::new(6), g.vb()).unwrap();
        let x = randn(101, 0f32, 3.0, (4, 6), &dev);
        let y = ln.forward(&x).unwrap();
        let w = Tensor::ones(6, DType::F32, &dev).unwrap();
        let b = Tensor::zeros(6, DType::F32, &dev).unwrap();
        let fused = candle_nn::ops::layer_norm(&x, &w, &b, 1e-5).unwrap();
        let d = (y.clone() - fused)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "{d}");
        let mean = y
            .mean_keepdim(1)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(mean < 1e-5);
    }

    #[test]
    fn gradient_check_f64() {
        let dev = Device::Cpu;
        let g = ParamGroup::with_dtype(1, DType::F64, &dev);
        let ln = LayerNorm::new(&LayerNormConfig::new(5), g.vb()).unwrap();
        // Non-trivial affine parameters.
        for (i, (name, var)) in g.named_vars().into_iter().enumerate() {
            var.set(&randn(102 + i as u64, 0f64, 1.0, 5, &dev)).unwrap();
            assert!(name == "weight" || name == "bias");
        }
        let x = Var::from_tensor(&randn(104, 0f64, 2.0, (3, 5), &dev)).unwrap();
        let r = randn(105, 0f64, 1.0, (3, 5), &dev);
        let mut inputs = vec![x.clone()];
        inputs.extend(g.vars());
        let rep = check_gradients(
            &inputs,
            || ln.forward(x.as_tensor())?.mul(&r)?.sum_all(),
            1e-6,
            100,
        )
        .unwrap();
        assert_eq!(rep.checked, 15 + 5 + 5);
        assert!(rep.max_abs_grad > 0.1);
        assert!(rep.max_rel_err < 1e-6, "{rep:?}");
    }

    #[test]
    fn rejects_bad_config_and_input() {
        let g = ParamGroup::new(0, &Device::Cpu);
        assert!(LayerNorm::new(&LayerNormConfig::new(0), g.vb()).is_err());
        let ln = LayerNorm::new(&LayerNormConfig::new(4), g.vb()).unwrap();
        assert!(ln
            .forward(&Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap())
            .is_err());
    }
}
