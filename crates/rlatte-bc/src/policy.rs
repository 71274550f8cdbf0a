//! What is cloned: the [`BcPolicy`] trait (an encoder + MLP actor giving the
//! pre-tanh Gaussian of RAD's squashed-Gaussian policy) and [`ClonedPolicy`],
//! the deterministic tanh(μ) controller handed to environment evaluation.

use candle_core::{Device, Tensor, Var};

use crate::dataset::{obs_len, PixelShape};
use crate::error::{BcError, Result};
use crate::preprocess::{centre_crop, check_shapes};

/// Pre-tanh Gaussian of the policy for a batch: both `[B, A]`.
#[derive(Debug, Clone)]
pub struct GaussianHead {
    /// Mean μ of u (before tanh).
    pub mu: Tensor,
    /// log σ of u (RAD bounds it to [−10, 2]).
    pub log_std: Tensor,
}

/// An actor that behaviour cloning can train: rlatte-sac's `Actor` (encoder →
/// MLP → squashed Gaussian) implements it through an adapter in the caller.
/// `Sync`: [`ClonedPolicy::act`] runs the policy on a rayon worker.
pub trait BcPolicy: Sync {
    /// Shape of one encoder input (u8, channels-first, stacked frames).
    fn input_shape(&self) -> PixelShape;

    /// Action dimensions.
    fn action_dim(&self) -> usize;

    /// Device of the parameters; batches are built there.
    fn device(&self) -> Device;

    /// The pre-tanh Gaussian for a u8 batch `[B, C, H, W]` of `input_shape()`.
    /// Gradients must flow into every parameter (the encoder is not detached).
    fn gaussian(&self, obs: &Tensor) -> Result<GaussianHead>;

    /// Every parameter that behaviour cloning trains.
    fn trainable_vars(&self) -> Vec<Var>;
}

/// The cloned policy as a controller: centre-crops a dataset-shaped stacked
/// observation to the encoder input and acts with tanh(μ).
pub struct ClonedPolicy<'a> {
    policy: &'a dyn BcPolicy,
    obs_shape: PixelShape,
}

impl<'a> ClonedPolicy<'a> {
    /// Wrap `policy` for observations shaped like the dataset's (`obs_shape`).
    pub fn new(policy: &'a dyn BcPolicy, obs_shape: PixelShape) -> Result<Self> {
        check_shapes(
            obs_shape,
            policy.input_shape(),
            rlatte_sac::AugmentationKind::None,
        )?;
        Ok(Self { policy, obs_shape })
    }

    /// Shape of the stacked observation `act` takes.
    pub fn obs_shape(&self) -> PixelShape {
        self.obs_shape
    }

    /// Deterministic action tanh(μ) for one stacked observation (u8, `obs_shape()`).
    ///
    /// Runs on a rayon worker ([`rlatte_nn::kernels::on_workers`]), as the
    /// SAC agent's `act` does.
    pub fn act(&self, obs: &[u8]) -> Result<Vec<f32>> {
        rlatte_nn::kernels::on_workers(|| self.act_here(obs))
    }

    /// [`Self::act`] on the calling thread.
    fn act_here(&self, obs: &[u8]) -> Result<Vec<f32>> {
        if obs.len() != obs_len(self.obs_shape) {
            return Err(BcError::Dataset(format!(
                "observation has {} bytes, the policy takes {:?} = {} bytes",
                obs.len(),
                self.obs_shape,
                obs_len(self.obs_shape)
            )));
        }
        let input = self.policy.input_shape();
        let mut cropped = Vec::with_capacity(obs_len(input));
        centre_crop(obs, self.obs_shape, input, &mut cropped)?;
        let t = Tensor::from_vec(
            cropped,
            (1, input.channels, input.height, input.width),
            &self.policy.device(),
        )?;
        let head = self.policy.gaussian(&t)?;
        Ok(head.mu.tanh()?.flatten_all()?.to_vec1::<f32>()?)
    }
}
