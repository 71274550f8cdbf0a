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
            return Err(NnError::config(
                "hidden_dims",
                "hidden layers must have at least one unit",
            ));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamGroup;
    use crate::test_util::randn;
    use candle_core::{DType, Device};

    #[test]
    fn shapes_names_and_relu_between_layers() {
        let g = ParamGroup::new(0, &Device::Cpu);
        let cfg = MlpConfig {
            input_dim: 5,
            hidden_dims: vec![8, 8],
            output_dim: 3,
        };
        let mlp = Mlp::new(&cfg, g.vb().pp("pi")).unwrap();
        assert_eq!(
            g.names(),
            vec![
                "pi.fc0.bias",
                "pi.fc0.weight",
                "pi.fc1.bias",
                "pi.fc1.weight",
                "pi.fc2.bias",
                "pi.fc2.weight"
            ]
        );
        let x = randn(121, 0f32, 1.0, (4, 5), &Device::Cpu);
        let y = mlp.forward(&x).unwrap();
        assert_eq!(y.dims(), &[4, 3]);
        // By hand: relu between layers, linear at the end (biases are zero).
        let l = mlp.layers();
        let h = l[1]
            .forward(&l[0].forward(&x).unwrap().relu().unwrap())
            .unwrap()
            .relu()
            .unwrap();
        let want = l[2].forward(&h).unwrap();
        let d = (y - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
        assert!(Mlp::new(
            &MlpConfig {
                hidden_dims: vec![0],
                ..cfg.clone()
            },
            g.vb()
        )
        .is_err());
        let _ = DType::F32;
    }
}
