//! The pieces of rlatte-sac that behaviour cloning trains and reads:
//! [`SacBcPolicy`], rlatte-sac's `Actor` (encoder → MLP → squashed Gaussian)
//! owning a trainable conv trunk, and [`ReplayDataset`], a saved replay buffer
//! seen as a [`BcDataset`].
//!
//! In SAC the actor's conv trunk belongs to the critic and is detached in the
//! actor update. Behaviour cloning has no critic loss, so here the trunk's
//! variables (built inside a `Critic` whose Q networks are never used) are
//! trained together with the actor's head and MLP through `Actor::dist`, which
//! does not detach.

use rlatte_nn::kernels::Compute;
use std::path::Path;
use std::sync::Mutex;

use candle_core::{Device, Tensor, Var};
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig, RLatteConfig};
use rlatte_nn::ParamGroup;
use rlatte_sac::actor::Actor;
use rlatte_sac::critic::Critic;
use rlatte_sac::AgentObsSpec;
use rlatte_sac::{
    ObservationConfig, PixelObservationConfig, ReplayBuffer, SacConfig, SampleBuffers,
};

use crate::config::BcArchitecture;
use crate::dataset::{BcDataset, PixelShape};
use crate::error::{BcError, Result};
use crate::policy::{BcPolicy, GaussianHead};

/// The encoder configuration of an architecture (every other field at the paper's default).
pub fn encoder_config(arch: BcArchitecture) -> EncoderConfig {
    match arch {
        BcArchitecture::RLatte { num_filters } => EncoderConfig::RLatte(RLatteConfig {
            num_filters,
            ..RLatteConfig::default()
        }),
        BcArchitecture::Pixel { num_filters } => EncoderConfig::Pixel(PixelEncoderConfig {
            num_filters,
            ..PixelEncoderConfig::default()
        }),
    }
}

/// rlatte-sac's actor, trained whole (trunk included) by behaviour cloning.
pub struct SacBcPolicy {
    actor: Actor,
    vars: Vec<Var>,
    input: PixelShape,
    action_dim: usize,
    device: Device,
    num_params: usize,
}

impl SacBcPolicy {
    /// Build the actor for `input`-shaped observations (the encoder input,
    /// after cropping) with `encoder`, MLP widths `hidden_dims` (the paper:
    /// `[1024, 1024]`), initialised from `seed`, computed with `compute`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        encoder: EncoderConfig,
        hidden_dims: Vec<usize>,
        input: PixelShape,
        action_dim: usize,
        seed: u64,
        compute: Compute,
        device: &Device,
    ) -> Result<Self> {
        let cfg = SacConfig {
            observation: ObservationConfig::Pixels(PixelObservationConfig {
                encoder,
                ..PixelObservationConfig::default()
            }),
            hidden_dims,
            compute,
            ..SacConfig::default()
        };
        let trunk_group = ParamGroup::new(seed, device);
        let actor_group = ParamGroup::new(seed.wrapping_add(0x9E37_79B9), device);
        let critic = Critic::new(
            &cfg,
            AgentObsSpec::Pixels(input),
            action_dim,
            trunk_group.vb(),
        )?;
        let actor = Actor::new(&cfg, &critic, action_dim, actor_group.vb())?;
        let mut vars: Vec<Var> = trunk_group
            .named_vars()
            .into_iter()
            .filter(|(name, _)| name.starts_with("encoder.trunk."))
            .map(|(_, v)| v)
            .collect();
        if vars.is_empty() {
            return Err(BcError::External(
                "no `encoder.trunk.*` variables found in the critic group: rlatte-sac's naming changed".into(),
            ));
        }
        vars.extend(actor_group.vars());
        let num_params = vars.iter().map(|v| v.as_tensor().elem_count()).sum();
        Ok(Self {
            actor,
            vars,
            input,
            action_dim,
            device: device.clone(),
            num_params,
        })
    }

    /// The paper's actor (`[1024, 1024]` MLP) with the encoder of `arch`,
    /// computed with `compute` ([`crate::BcConfig::compute`]).
    pub fn for_architecture(
        arch: BcArchitecture,
        input: PixelShape,
        action_dim: usize,
        seed: u64,
        compute: Compute,
        device: &Device,
    ) -> Result<Self> {
        Self::new(
            encoder_config(arch),
            vec![1024, 1024],
            input,
            action_dim,
            seed,
            compute,
            device,
        )
    }

    /// Trainable parameters (trunk, head and MLP).
    pub fn num_params(&self) -> usize {
        self.num_params
    }
}

impl BcPolicy for SacBcPolicy {
    fn input_shape(&self) -> PixelShape {
        self.input
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn device(&self) -> Device {
        self.device.clone()
    }

    fn gaussian(&self, obs: &Tensor) -> Result<GaussianHead> {
        let dist = self.actor.dist(obs)?;
        Ok(GaussianHead {
            mu: dist.mu().clone(),
            log_std: dist.log_std().clone(),
        })
    }

    fn trainable_vars(&self) -> Vec<Var> {
        self.vars.clone()
    }
}

/// A replay file saved by rlatte-sac (`ReplayBuffer::save`) as a behaviour-cloning dataset.
///
/// Episode ids come from the stored flags: a new episode starts after every
/// terminated or truncated transition (the valid transitions are in time order).
pub struct ReplayDataset {
    buffer: ReplayBuffer,
    shape: PixelShape,
    episodes: Vec<usize>,
    actions: Vec<f32>,
    scratch: Mutex<SampleBuffers>,
}

impl ReplayDataset {
    /// Load `path`; truncated, foreign or wrong-version files are rlatte-sac's
    /// `BadFile` errors, a state-only or empty buffer is a dataset error.
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_buffer(ReplayBuffer::load(path)?).map_err(|e| match e {
            BcError::Dataset(m) => BcError::Dataset(format!("{}: {m}", path.display())),
            e => e,
        })
    }

    /// Wrap a buffer in memory.
    pub fn from_buffer(buffer: ReplayBuffer) -> Result<Self> {
        let stacked = buffer.stacked_shape().ok_or_else(|| {
            BcError::Dataset(
                "the replay buffer stores no pixels (state-only run): collect with pixels".into(),
            )
        })?;
        if buffer.is_empty() {
            return Err(BcError::Dataset(
                "the replay buffer holds no valid transition".into(),
            ));
        }
        let shape = PixelShape {
            channels: stacked.channels,
            height: stacked.height,
            width: stacked.width,
        };
        // Actions and episode ends only: no pixel stack is built here, so
        // reading the dataset allocates no more than the file holds.
        let n = buffer.len();
        let mut episodes = Vec::with_capacity(n);
        let mut actions = Vec::with_capacity(n * buffer.layout().action_dim);
        let mut episode = 0usize;
        for p in buffer.positions() {
            actions.extend_from_slice(buffer.action(p)?);
            episodes.push(episode);
            let (terminated, truncated) = buffer.ended(p)?;
            if terminated || truncated {
                episode += 1;
            }
        }
        Ok(Self {
            buffer,
            shape,
            episodes,
            actions,
            scratch: Mutex::new(SampleBuffers::default()),
        })
    }

    /// The underlying buffer.
    pub fn buffer(&self) -> &ReplayBuffer {
        &self.buffer
    }

    /// Number of distinct episodes.
    pub fn num_episodes(&self) -> usize {
        self.episodes.last().map_or(0, |e| e + 1)
    }
}

impl BcDataset for ReplayDataset {
    fn len(&self) -> usize {
        self.episodes.len()
    }

    fn obs_shape(&self) -> PixelShape {
        self.shape
    }

    fn action_dim(&self) -> usize {
        self.buffer.layout().action_dim
    }

    fn episode(&self, index: usize) -> usize {
        self.episodes[index]
    }

    fn append(&self, index: usize, obs: &mut Vec<u8>, actions: &mut Vec<f32>) -> Result<()> {
        self.append_batch(&[index], obs, actions)
    }

    fn append_actions(&self, indices: &[usize], actions: &mut Vec<f32>) -> Result<()> {
        let dim = self.buffer.layout().action_dim;
        for &i in indices {
            let row = self.actions.get(i * dim..(i + 1) * dim).ok_or_else(|| {
                BcError::Dataset(format!("transition {i} out of range (len {})", self.len()))
            })?;
            actions.extend_from_slice(row);
        }
        Ok(())
    }

    fn append_batch(
        &self,
        indices: &[usize],
        obs: &mut Vec<u8>,
        actions: &mut Vec<f32>,
    ) -> Result<()> {
        let mut out = self
            .scratch
            .lock()
            .map_err(|_| BcError::External("replay scratch buffer poisoned".into()))?;
        self.buffer.gather_into(indices, &mut out)?;
        obs.extend_from_slice(&out.obs_pixels);
        actions.extend_from_slice(&out.action);
        Ok(())
    }
}
