//! The twin critic: an observation encoder (conv trunk + head for pixels, the
//! identity for states) and two Q MLPs on `[features; action]`. The target
//! critic is a second [`Critic`] in its own parameter group.
//!
//! Parameter names: `encoder.trunk.*`, `encoder.head.*` (pixels only),
//! `q1.fc{i}.*`, `q2.fc{i}.*`.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_encoder::{Encoder, EncoderTrunk};
use rlatte_nn::{Mlp, MlpConfig};

use crate::agent::AgentObsSpec;
use crate::config::{ObservationConfig, SacConfig};
use crate::error::Result;

/// How observations become features: the pixel encoder, or the state as is.
#[derive(Debug, Clone)]
pub enum ObsEncoder {
    /// Conv trunk and head.
    Pixels(Box<Encoder>),
    /// The flattened state is the feature vector.
    State {
        /// State length.
        dim: usize,
    },
}

impl ObsEncoder {
    /// The encoder `cfg.observation` asks for, for observations `obs`,
    /// computed with `cfg.compute` (trunk under `vb.pp("trunk")`, head under
    /// `vb.pp("head")`); an error when the config and the observations
    /// disagree (pixels vs state).
    pub fn new(cfg: &SacConfig, obs: AgentObsSpec, vb: VarBuilder) -> Result<Self> {
        match (&cfg.observation, obs) {
            (ObservationConfig::Pixels(p), AgentObsSpec::Pixels(shape)) => Ok(ObsEncoder::Pixels(
                Box::new(Encoder::new(&p.encoder, shape, cfg.compute, vb)?),
            )),
            (ObservationConfig::State, AgentObsSpec::State(dim)) => Ok(ObsEncoder::State { dim }),
            _ => Err(crate::SacError::Config(
                "observation config and observation dims disagree (pixels vs state)".into(),
            )),
        }
    }

    /// Trunk output (conv features `[B, D]`, or the state itself).
    pub fn trunk(&self, obs: &Tensor) -> Result<Tensor> {
        match self {
            ObsEncoder::Pixels(e) => Ok(e.forward_trunk(obs)?),
            ObsEncoder::State { .. } => Ok(obs.clone()),
        }
    }

    /// R-LAtte's σ (`[C]`) when the trunk has one.
    pub fn sigma(&self) -> Option<&Tensor> {
        match self {
            ObsEncoder::Pixels(e) => e.trunk().sigma(),
            ObsEncoder::State { .. } => None,
        }
    }

    /// Head on trunk output (identity for states).
    pub fn head(&self, trunk: &Tensor) -> Result<Tensor> {
        match self {
            ObsEncoder::Pixels(e) => Ok(e.forward_head(trunk)?),
            ObsEncoder::State { .. } => Ok(trunk.clone()),
        }
    }

    /// Feature width.
    pub fn feature_dim(&self) -> usize {
        match self {
            ObsEncoder::Pixels(e) => e.feature_dim(),
            ObsEncoder::State { dim } => *dim,
        }
    }

    /// The conv trunk, for pixels.
    pub fn conv_trunk(&self) -> Option<&EncoderTrunk> {
        match self {
            ObsEncoder::Pixels(e) => Some(e.trunk()),
            ObsEncoder::State { .. } => None,
        }
    }
}

/// Twin Q networks on a shared encoder.
#[derive(Debug, Clone)]
pub struct Critic {
    encoder: ObsEncoder,
    q1: Mlp,
    q2: Mlp,
}

impl Critic {
    /// Build under `vb` (a critic or target parameter group).
    pub fn new(
        cfg: &SacConfig,
        obs: AgentObsSpec,
        action_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let encoder = ObsEncoder::new(cfg, obs, vb.pp("encoder"))?;
        let q = MlpConfig {
            input_dim: encoder.feature_dim() + action_dim,
            hidden_dims: cfg.hidden_dims.clone(),
            output_dim: 1,
            kernels: cfg.compute.kernels,
            ..MlpConfig::default()
        };
        let q1 = Mlp::new(&q, vb.pp("q1"))?;
        let q2 = Mlp::new(&q, vb.pp("q2"))?;
        Ok(Self { encoder, q1, q2 })
    }

    /// The encoder.
    pub fn encoder(&self) -> &ObsEncoder {
        &self.encoder
    }

    /// `(Q1, Q2)`, each `[B, 1]`, from encoder features `[B, F]` and actions `[B, A]`.
    pub fn q_from_features(&self, features: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[features, action], 1)?;
        Ok((self.q1.forward(&x)?, self.q2.forward(&x)?))
    }

    /// `(Q1, Q2)` from trunk output (head applied here).
    pub fn q_from_trunk(&self, trunk: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        self.q_from_features(&self.encoder.head(trunk)?, action)
    }

    /// `(Q1, Q2)` from observations, gradients flowing into the whole encoder.
    pub fn q(&self, obs: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        self.q_from_trunk(&self.encoder.trunk(obs)?, action)
    }
}
