//! The actor: the critic's conv trunk (shared variables, detached in the actor
//! update), its own encoder head, and an MLP `F → 1024 → 1024 → 2|A|` giving
//! the tanh-squashed Gaussian (μ, raw log σ).
//!
//! Parameter names in the actor group: `encoder.head.*` (pixels only) and
//! `mlp.fc{i}.*`. The trunk's variables stay in the critic's group, so the
//! actor's optimizer never sees them.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_encoder::Encoder;
use rlatte_nn::{Mlp, MlpConfig, SquashedGaussian};

use crate::agent::AgentObsSpec;
use crate::config::{ObservationConfig, SacConfig};
use crate::critic::{Critic, ObsEncoder};
use crate::error::{Result, SacError};

/// The policy network.
#[derive(Debug, Clone)]
pub struct Actor {
    encoder: ObsEncoder,
    mlp: Mlp,
}

impl Actor {
    /// Build under `vb` (the actor's group), tying the trunk to `critic`'s.
    pub fn new(
        cfg: &SacConfig,
        critic: &Critic,
        action_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let encoder = match (&cfg.observation, critic.encoder()) {
            (ObservationConfig::Pixels(p), ObsEncoder::Pixels(e)) => ObsEncoder::Pixels(Box::new(
                Encoder::with_shared_trunk(&p.encoder, e.trunk().clone(), vb.pp("encoder"))?,
            )),
            (ObservationConfig::State, ObsEncoder::State { dim }) => {
                ObsEncoder::State { dim: *dim }
            }
            _ => {
                return Err(SacError::Config(
                    "actor and critic observation kinds differ".into(),
                ))
            }
        };
        Self::with_encoder(cfg, encoder, action_dim, vb)
    }

    /// An actor that owns its whole encoder (trunk under `encoder.trunk.*`,
    /// head under `encoder.head.*`, MLP under `mlp.*`), for behaviour cloning:
    /// [`Actor::dist`] then trains trunk, head and MLP together.
    pub fn standalone(
        cfg: &SacConfig,
        obs: AgentObsSpec,
        action_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let encoder = ObsEncoder::new(cfg, obs, vb.pp("encoder"))?;
        Self::with_encoder(cfg, encoder, action_dim, vb)
    }

    fn with_encoder(
        cfg: &SacConfig,
        encoder: ObsEncoder,
        action_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mlp = Mlp::new(
            &MlpConfig {
                input_dim: encoder.feature_dim(),
                hidden_dims: cfg.hidden_dims.clone(),
                output_dim: 2 * action_dim,
                kernels: cfg.compute.kernels,
                ..MlpConfig::default()
            },
            vb.pp("mlp"),
        )?;
        Ok(Self { encoder, mlp })
    }

    /// The encoder (trunk shared with the critic).
    pub fn encoder(&self) -> &ObsEncoder {
        &self.encoder
    }

    /// The policy from trunk output `[B, D]` (detach it first for the actor update).
    pub fn dist_from_trunk(&self, trunk: &Tensor) -> Result<SquashedGaussian> {
        let h = self.encoder.head(trunk)?;
        Ok(SquashedGaussian::from_actor_output(&self.mlp.forward(&h)?)?)
    }

    /// The policy from observations (trunk computed here, not detached).
    pub fn dist(&self, obs: &Tensor) -> Result<SquashedGaussian> {
        self.dist_from_trunk(&self.encoder.trunk(obs)?)
    }
}
