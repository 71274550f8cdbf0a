//! What one Dreamer training step reports ([`TrainStepMetrics`]); the caller
//! logs it.

use serde::{Deserialize, Serialize};

/// Losses and statistics of one training step (world model, actor, value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainStepMetrics {
    /// 0-based index of this training step over the run.
    pub train_step: u64,
    /// `kl_scale · max(KL, free nats) − image log-lik − reward log-lik`.
    pub model_loss: f32,
    /// Mean image log-likelihood per frame (nats, summed over 64·64·3 values).
    pub image_log_lik: f32,
    /// Mean reward log-likelihood per step.
    pub reward_log_lik: f32,
    /// Mean KL(posterior ‖ prior) per step, before the free-nats floor.
    pub kl: f32,
    /// `−mean(discount weight · λ-return)` over the imagined trajectories.
    pub actor_loss: f32,
    /// `−mean(discount weight · value log-lik of the λ-return)`.
    pub value_loss: f32,
    /// Mean imagined reward.
    pub imagined_reward: f32,
    /// Mean std of the actor's pre-tanh Gaussian along the imagined trajectories.
    pub actor_std: f32,
    /// Global gradient norms before clipping: world model, actor, value.
    pub grad_norms: [f32; 3],
}
