//! [`Actor`]: Dreamer's action model, an ELU MLP (4 × 400) from the model
//! state to a tanh-transformed diagonal Gaussian ([`crate::distributions::actor_normal`]).
//! Training actions are reparameterised samples `tanh(μ + σε)`; the
//! deterministic action is the distribution's mode as Dreamer estimates it,
//! the most likely of `K` samples.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;
use rand_distr::StandardNormal;
use rlatte_nn::{Activation, Mlp, MlpConfig, WeightInit};

use crate::config::DreamerConfig;
use crate::distributions::{actor_normal, tanh_normal_log_prob};
use crate::error::Result;

/// The action model; parameters `mlp.fc{0..L}.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct Actor {
    mlp: Mlp,
    action_dim: usize,
    mean_scale: f64,
    init_std: f64,
    min_std: f64,
    mode_samples: usize,
}

impl Actor {
    /// Build (or reuse from `vb`) the network for `action_dim` actions.
    pub fn new(cfg: &DreamerConfig, action_dim: usize, vb: VarBuilder) -> Result<Self> {
        let mlp = Mlp::new(
            &MlpConfig {
                input_dim: cfg.feature_size(),
                hidden_dims: vec![cfg.units; cfg.actor_layers],
                output_dim: 2 * action_dim,
                activation: Activation::Elu,
                init: WeightInit::GlorotUniform,
                kernels: cfg.compute.kernels,
            },
            vb.pp("mlp"),
        )?;
        Ok(Self {
            mlp,
            action_dim,
            mean_scale: cfg.actor_mean_scale,
            init_std: cfg.actor_init_std,
            min_std: cfg.actor_min_std,
            mode_samples: cfg.actor_mode_samples,
        })
    }

    /// Mean and std of the pre-tanh Gaussian, each `[N, A]`.
    pub fn normal(&self, feat: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        actor_normal(
            &self.mlp.forward(feat)?,
            self.mean_scale,
            self.init_std,
            self.min_std,
        )
    }

    /// A reparameterised sample `tanh(μ + σ ε)` for `eps: [N, A]`; gradients
    /// reach the actor's parameters and `feat`.
    pub fn sample(&self, feat: &Tensor, eps: &Tensor) -> candle_core::Result<Tensor> {
        let (mean, std) = self.normal(feat)?;
        (mean + (std * eps)?)?.tanh()
    }

    /// The deterministic action for one state (`feat: [1, F]`): of
    /// `mode_samples` samples, the one of highest log-probability.
    pub fn mode(&self, feat: &Tensor, rng: &mut impl Rng) -> Result<Vec<f32>> {
        let (mean, std) = self.normal(feat)?;
        let mean: Vec<f64> = mean
            .flatten_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_vec1()?;
        let std: Vec<f64> = std
            .flatten_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_vec1()?;
        let mut best = (f64::NEG_INFINITY, mean.clone());
        for _ in 0..self.mode_samples {
            let u: Vec<f64> = mean
                .iter()
                .zip(&std)
                .map(|(m, s)| m + s * rng.sample::<f64, _>(StandardNormal))
                .collect();
            let lp = tanh_normal_log_prob(&u, &mean, &std);
            if lp > best.0 {
                best = (lp, u);
            }
        }
        Ok(best.1.iter().map(|u| u.tanh() as f32).collect())
    }

    /// Number of action dimensions.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
}
