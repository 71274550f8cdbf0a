//! [`Mlp`]: a stack of [`Linear`] layers with an [`Activation`] between them
//! (none after the last): ReLU for RAD's actor and Q networks, ELU for
//! Dreamer's heads.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::init::WeightInit;
use crate::kernels::Kernels;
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
    /// The non-linearity after every hidden layer.
    pub activation: Activation,
    /// How every layer's weight is initialised.
    pub init: WeightInit,
    /// Which kernels compute every layer ([`LinearConfig::kernels`]).
    pub kernels: Kernels,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            input_dim: 50,
            hidden_dims: vec![1024, 1024],
            output_dim: 1,
            activation: Activation::Relu,
            init: WeightInit::Orthogonal,
            kernels: Kernels::Fast,
        }
    }
}

/// An element-wise non-linearity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Activation {
    /// `max(x, 0)` (RAD).
    #[default]
    Relu,
    /// `x` for `x > 0`, `eˣ − 1` otherwise (Dreamer).
    Elu,
}

impl Activation {
    /// Apply the non-linearity.
    pub fn apply(self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Activation::Relu => x.relu(),
            Activation::Elu => elu(x),
        }
    }
}

/// `elu(x) = x` for `x > 0`, `eˣ − 1` otherwise, differentiable (candle's
/// own `elu` has no backward): the fused op [`crate::kernels::elu`].
pub fn elu(x: &Tensor) -> candle_core::Result<Tensor> {
    crate::kernels::elu(x)
}

/// `Linear → act → … → Linear`; layer `i` is named `fc{i}` under the builder.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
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
            .map(|(i, d)| {
                let lin = LinearConfig {
                    init: cfg.init,
                    kernels: cfg.kernels,
                    ..LinearConfig::new(d[0], d[1])
                };
                Linear::new(&lin, vb.pp(format!("fc{i}")))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layers,
            activation: cfg.activation,
        })
    }

    /// The layers in order.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// The same network with every parameter detached
    /// ([`Linear::detached`]): gradients reach its input, none its
    /// parameters.
    pub fn detached(&self) -> Self {
        Self {
            layers: self.layers.iter().map(Linear::detached).collect(),
            activation: self.activation,
        }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.layers.len();
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = match self.activation {
                // one fused op per hidden layer
                Activation::Elu if i + 1 < n => l.forward_elu(&h)?,
                _ if i + 1 < n => self.activation.apply(&l.forward(&h)?)?,
                _ => l.forward(&h)?,
            };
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
            ..MlpConfig::default()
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

    #[test]
    fn elu_matches_its_definition_and_its_gradient_checks() {
        let dev = Device::Cpu;
        let xs = [-3.0f64, -0.5, -1e-3, 0.0, 1e-3, 0.7, 4.0];
        let x = Tensor::new(&xs, &dev).unwrap();
        let y = elu(&x).unwrap().to_vec1::<f64>().unwrap();
        for (v, &x) in y.iter().zip(&xs) {
            let want = if x > 0.0 { x } else { x.exp() - 1.0 };
            assert!((v - want).abs() < 1e-15, "elu({x}) = {v}, want {want}");
        }
        let var = candle_core::Var::from_tensor(&randn(7, 0f64, 2.0, (5, 6), &dev)).unwrap();
        let report = crate::gradcheck::check_gradients(
            std::slice::from_ref(&var),
            || elu(var.as_tensor())?.sqr()?.sum_all(),
            1e-6,
            30,
        )
        .unwrap();
        assert!(report.max_rel_err < 1e-6, "{report:?}");
        assert!(report.max_abs_grad > 0.1);
    }

    #[test]
    fn glorot_mlp_draws_uniform_weights_within_the_limit() {
        let g = ParamGroup::new(3, &Device::Cpu);
        let cfg = MlpConfig {
            input_dim: 30,
            hidden_dims: vec![50],
            output_dim: 20,
            activation: Activation::Elu,
            init: WeightInit::GlorotUniform,
            ..MlpConfig::default()
        };
        let mlp = Mlp::new(&cfg, g.vb()).unwrap();
        let w = mlp.layers()[0]
            .weight()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let limit = (6.0f32 / 80.0).sqrt();
        assert!(w.iter().all(|v| v.abs() <= limit));
        // Uniform on ±limit has variance limit²/3; 1500 draws land close to it.
        let var = w.iter().map(|v| v * v).sum::<f32>() / w.len() as f32;
        assert!(
            (var / (limit * limit / 3.0) - 1.0).abs() < 0.1,
            "variance {var}"
        );
        // ELU between the layers: a negative pre-activation stays above −1.
        let x = randn(5, 0f32, 3.0, (8, 30), &Device::Cpu);
        let h = elu(&mlp.layers()[0].forward(&x).unwrap()).unwrap();
        let want = mlp.layers()[1].forward(&h).unwrap();
        let got = mlp.forward(&x).unwrap();
        let d = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn a_detached_network_passes_the_same_input_gradient_and_none_to_its_parameters() {
        let dev = Device::Cpu;
        let g = ParamGroup::new(3, &dev);
        let cfg = MlpConfig {
            input_dim: 5,
            hidden_dims: vec![7, 6],
            output_dim: 2,
            activation: Activation::Elu,
            ..MlpConfig::default()
        };
        let mlp = Mlp::new(&cfg, g.vb()).unwrap();
        let x = candle_core::Var::from_tensor(&randn(7, 0f32, 1.0, (9, 5), &dev)).unwrap();
        let loss = |net: &Mlp| {
            let y = net.forward(x.as_tensor()).unwrap();
            let l = y.sqr().unwrap().sum_all().unwrap();
            (values(&y), l.backward().unwrap())
        };
        let (y_live, live) = loss(&mlp);
        let (y_frozen, frozen) = loss(&mlp.detached());
        assert_eq!(y_live, y_frozen);
        let gx = |gs: &candle_core::backprop::GradStore| values(gs.get(x.as_tensor()).unwrap());
        assert_eq!(gx(&live), gx(&frozen));
        assert!(gx(&live).iter().any(|v| *v != 0.0));
        assert_eq!(g.vars().len(), 6);
        for v in g.vars() {
            assert!(live.get(v.as_tensor()).is_some());
            assert!(frozen.get(v.as_tensor()).is_none());
        }
    }
}
