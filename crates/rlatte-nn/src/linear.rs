//! [`Linear`]: a fully connected layer `y = x Wᵀ + b` with RAD's init
//! (orthogonal weight, zero bias).

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::init;
use crate::kernels::Kernels;

/// Configuration of a [`Linear`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinearConfig {
    /// Input features.
    pub in_features: usize,
    /// Output features.
    pub out_features: usize,
    /// Whether the layer has a bias (initialised to zero).
    pub bias: bool,
    /// Gain of the orthogonal weight init (1 for RAD's linear layers).
    pub gain: f64,
    /// How the weight is initialised (RAD's orthogonal unless chosen otherwise).
    pub init: init::WeightInit,
    /// Which kernels compute the product ([`Kernels::Fast`]: our dense op
    /// on the CPU; `Reference`: candle's `matmul`; `Im2col` is `Fast` here).
    pub kernels: Kernels,
}

impl Default for LinearConfig {
    fn default() -> Self {
        Self {
            in_features: 1,
            out_features: 1,
            bias: true,
            gain: 1.0,
            init: init::WeightInit::Orthogonal,
            kernels: Kernels::Fast,
        }
    }
}

impl LinearConfig {
    /// `in_features → out_features` with bias and gain 1.
    pub fn new(in_features: usize, out_features: usize) -> Self {
        Self {
            in_features,
            out_features,
            ..Self::default()
        }
    }
}

/// A linear layer; parameters `weight: [out, in]` and `bias: [out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    kernels: Kernels,
}

impl Linear {
    /// Build (or reuse from `vb`) the parameters `weight` and `bias`.
    pub fn new(cfg: &LinearConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.in_features == 0 || cfg.out_features == 0 {
            return Err(NnError::config(
                "in_features/out_features",
                format!(
                    "linear layer {} -> {} has a zero size",
                    cfg.in_features, cfg.out_features
                ),
            ));
        }
        let weight = match cfg.init {
            init::WeightInit::Orthogonal => {
                init::orthogonal(&vb, cfg.out_features, cfg.in_features, "weight", cfg.gain)?
            }
            init::WeightInit::GlorotUniform => init::glorot_uniform(
                &vb,
                &[cfg.out_features, cfg.in_features],
                cfg.in_features,
                cfg.out_features,
                "weight",
            )?,
        };
        let bias = if cfg.bias {
            Some(init::zeros(&vb, &[cfg.out_features], "bias")?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            kernels: cfg.kernels,
        })
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The same layer with its parameters detached from the autograd graph
    /// (candle's [`Tensor::detach`]: the same storage, no copy). Gradients
    /// still flow through it to its input, but a backward pass computes none
    /// for its weight or bias: for differentiating through a network that
    /// the loss at hand must not train, without the cost of the parameter
    /// gradients (Dreamer's actor loss through the world model).
    pub fn detached(&self) -> Self {
        Self {
            weight: self.weight.detach(),
            bias: self.bias.as_ref().map(Tensor::detach),
            kernels: self.kernels,
        }
    }
}

impl Linear {
    /// `elu(self.forward(x))`, fused into one op on the fast CPU path
    /// ([`crate::kernels::linear_elu`]).
    pub fn forward_elu(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        crate::kernels::linear_elu(x, &self.weight, self.bias.as_ref(), self.kernels)
    }
}

impl Module for Linear {
    /// `x: [.., in] → [.., out]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        crate::kernels::linear(x, &self.weight, self.bias.as_ref(), self.kernels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamGroup;
    use crate::test_util::randn;
    use candle_core::Device;

    #[test]
    fn computes_x_w_t_plus_b_with_orthogonal_rows() {
        let dev = Device::Cpu;
        let g = ParamGroup::with_dtype(0, candle_core::DType::F64, &dev);
        let l = Linear::new(&LinearConfig::new(6, 4), g.vb()).unwrap();
        g.get("bias")
            .unwrap()
            .set(&Tensor::new(&[1.0f64, 2.0, 3.0, 4.0], &dev).unwrap())
            .unwrap();
        let w = l.weight().to_vec2::<f64>().unwrap();
        for a in 0..4 {
            for b in 0..4 {
                let d: f64 = (0..6).map(|j| w[a][j] * w[b][j]).sum();
                assert!((d - if a == b { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        let x = randn(111, 0f64, 1.0, (3, 6), &dev);
        let y = l.forward(&x).unwrap().to_vec2::<f64>().unwrap();
        let xv = x.to_vec2::<f64>().unwrap();
        for i in 0..3 {
            for o in 0..4 {
                let want: f64 = (0..6).map(|j| xv[i][j] * w[o][j]).sum::<f64>() + (o + 1) as f64;
                assert!((y[i][o] - want).abs() < 1e-12);
            }
        }
        assert!(Linear::new(&LinearConfig::new(0, 4), g.vb().pp("z")).is_err());
    }
}
