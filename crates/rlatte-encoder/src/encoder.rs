//! [`Encoder`]: a trunk and a head, how SAC ties the actor's trunk to the
//! critic's, and [`param_count`].
//!
//! Parameter names under the builder given to [`Encoder::new`]: `trunk.*`
//! (conv layers, σ) and `head.fc.*`, `head.ln.*`.
//!
//! **Tying (SAC-AE / RAD).** The critic builds `Encoder::new(cfg, obs, compute, critic_vb.pp("encoder"))`;
//! its trunk's variables live in the *critic's* parameter group. The actor
//! builds `Encoder::with_shared_trunk(cfg, critic_encoder.trunk().clone(), actor_vb.pp("encoder"))`:
//! the clone holds the same variables (candle tensors share storage), and only
//! the head's variables are created in the actor's group. The actor's update
//! should use [`Encoder::forward_detached`] so that only the critic loss
//! moves the trunk, and the actor's optimizer never sees the trunk's variables.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_nn::kernels::Compute;
use rlatte_nn::ParamGroup;

use crate::config::EncoderConfig;
use crate::error::Result;
use crate::head::EncoderHead;
use crate::trunk::{AttentionMaps, EncoderTrunk, PixelShape};

/// An observation encoder: [`EncoderTrunk`] then [`EncoderHead`].
#[derive(Debug, Clone)]
pub struct Encoder {
    cfg: EncoderConfig,
    trunk: EncoderTrunk,
    head: EncoderHead,
}

fn head_tanh(cfg: &EncoderConfig) -> bool {
    match cfg {
        EncoderConfig::Pixel(c) => c.tanh,
        EncoderConfig::RLatte(c) => c.tanh,
    }
}

impl Encoder {
    /// Build trunk (`vb.pp("trunk")`) and head (`vb.pp("head")`), validating
    /// `cfg` against `obs` first. Every op is computed with `compute`
    /// (precision and kernels, like the dtype and device a `VarBuilder`
    /// carries: given by whoever builds the encoder, e.g. from
    /// `rlatte_sac::SacConfig::compute`).
    pub fn new(
        cfg: &EncoderConfig,
        obs: PixelShape,
        compute: Compute,
        vb: VarBuilder,
    ) -> Result<Self> {
        let trunk = EncoderTrunk::new(cfg, obs, compute, vb.pp("trunk"))?;
        Self::with_shared_trunk(cfg, trunk, vb)
    }

    /// An encoder that reuses `trunk` (typically the critic's, cloned) with a
    /// head of its own built under `vb.pp("head")`, computed like the trunk.
    /// `cfg` gives the head's width and tanh; it must describe the same
    /// encoder as the trunk.
    pub fn with_shared_trunk(
        cfg: &EncoderConfig,
        trunk: EncoderTrunk,
        vb: VarBuilder,
    ) -> Result<Self> {
        let head = EncoderHead::new(
            trunk.output_dim(),
            cfg.feature_dim(),
            head_tanh(cfg),
            trunk.compute().kernels,
            vb.pp("head"),
        )?;
        Ok(Self {
            cfg: *cfg,
            trunk,
            head,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// How the encoder's ops are computed (given at construction).
    pub fn compute(&self) -> Compute {
        self.trunk.compute()
    }

    /// The trunk (clone it to share it).
    pub fn trunk(&self) -> &EncoderTrunk {
        &self.trunk
    }

    /// The head.
    pub fn head(&self) -> &EncoderHead {
        &self.head
    }

    /// Output features (the head's width, 50 by default).
    pub fn feature_dim(&self) -> usize {
        self.head.out_dim()
    }

    /// Flattened trunk width D.
    pub fn trunk_dim(&self) -> usize {
        self.trunk.output_dim()
    }

    /// The observation shape the encoder expects.
    pub fn obs_shape(&self) -> PixelShape {
        self.trunk.obs_shape()
    }

    /// Features `[B, feature_dim]` of raw observations `[B, 3k, H, W]` (0..=255,
    /// frames oldest first).
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        self.forward_head(&self.forward_trunk(obs)?)
    }

    /// The trunk's flattened output `[B, D]`.
    pub fn forward_trunk(&self, obs: &Tensor) -> Result<Tensor> {
        self.trunk.forward(obs)
    }

    /// The head on trunk features `[B, D]`.
    pub fn forward_head(&self, features: &Tensor) -> Result<Tensor> {
        Ok(self.head.forward(features)?)
    }

    /// The head on the *detached* trunk output: gradients reach the head only
    /// (the actor's view in SAC).
    pub fn forward_detached(&self, obs: &Tensor) -> Result<Tensor> {
        self.forward_head(&self.forward_trunk(obs)?.detach())
    }

    /// The intermediate maps (R-LAtte only).
    pub fn forward_maps(&self, obs: &Tensor) -> Result<AttentionMaps> {
        self.trunk.forward_maps(obs)
    }
}

impl Module for Encoder {
    fn forward(&self, obs: &Tensor) -> candle_core::Result<Tensor> {
        Encoder::forward(self, obs).map_err(candle_core::Error::wrap)
    }
}

/// Parameter counts of one encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamCount {
    /// Scalars in the trunk (convs, σ).
    pub trunk: usize,
    /// Scalars in the head (fc, LayerNorm).
    pub head: usize,
}

impl ParamCount {
    /// trunk + head.
    pub fn total(&self) -> usize {
        self.trunk + self.head
    }
}

/// Count the parameters of `cfg` for observations `obs` by building it on the CPU.
pub fn param_count(cfg: &EncoderConfig, obs: PixelShape) -> Result<ParamCount> {
    let group = ParamGroup::with_dtype(0, DType::F32, &Device::Cpu);
    Encoder::new(cfg, obs, Compute::default(), group.vb())?;
    let mut count = ParamCount { trunk: 0, head: 0 };
    for (name, var) in group.named_vars() {
        if name.starts_with("trunk.") {
            count.trunk += var.elem_count();
        } else {
            count.head += var.elem_count();
        }
    }
    Ok(count)
}
