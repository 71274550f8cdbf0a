//! Dreamer's configuration: [`DreamerConfig`] (networks, losses, imagination,
//! optimisers) and [`DreamerTrainConfig`] (replay, data collection, training
//! schedule, evaluation, checkpoints). Defaults are Dreamer v1's for the
//! DeepMind Control Suite (Hafner et al. 2019, "Dream to Control", and the
//! defaults of its public reference implementation, danijar/dreamer).

use rlatte_nn::kernels::Compute;
use serde::{Deserialize, Serialize};

use crate::error::{DreamerError, Result};

/// Networks, losses, imagination and optimisers of a Dreamer agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DreamerConfig {
    /// Side of the square RGB observation (64).
    pub image_size: usize,
    /// Channels of the first encoder convolution; the four layers have
    /// `depth × [1, 2, 4, 8]` channels (32 → 32, 64, 128, 256).
    pub cnn_depth: usize,
    /// Size of the deterministic (GRU) state (200).
    pub deter_size: usize,
    /// Size of the stochastic (diagonal Gaussian) state (30).
    pub stoch_size: usize,
    /// Width of the RSSM's dense layers (200).
    pub hidden_size: usize,
    /// Lower bound added to the softplus of the latent standard deviation (0.1).
    pub min_latent_std: f64,
    /// Width of the reward, value and actor layers (400).
    pub units: usize,
    /// Hidden layers of the reward head (2).
    pub reward_layers: usize,
    /// Hidden layers of the value head (3).
    pub value_layers: usize,
    /// Hidden layers of the actor (4).
    pub actor_layers: usize,
    /// The actor's mean is `mean_scale · tanh(μ / mean_scale)` (5).
    pub actor_mean_scale: f64,
    /// The actor's std is `softplus(s + softplus⁻¹(init_std)) + min_std`: the
    /// std of a zero output (5).
    pub actor_init_std: f64,
    /// The actor's minimum standard deviation (1e-4).
    pub actor_min_std: f64,
    /// Samples drawn to pick the actor's mode (the most likely of them) when
    /// acting deterministically (100).
    pub actor_mode_samples: usize,
    /// KL nats below which the KL term gives no gradient (3).
    pub free_nats: f64,
    /// Weight of the KL term (1).
    pub kl_scale: f64,
    /// Imagination horizon (15).
    pub horizon: usize,
    /// Discount of the imagined returns (0.99).
    pub discount: f64,
    /// λ of the λ-returns (0.95).
    pub lambda: f64,
    /// World-model learning rate (6e-4).
    pub model_lr: f64,
    /// Value learning rate (8e-5).
    pub value_lr: f64,
    /// Actor learning rate (8e-5).
    pub actor_lr: f64,
    /// Adam's ε (1e-7, the Keras default the reference implementation keeps).
    pub adam_eps: f64,
    /// Global gradient-norm bound of each optimiser (100).
    pub grad_clip: f64,
    /// Standard deviation of the Gaussian noise added to training actions,
    /// clipped to [−1, 1] (0.3).
    pub expl_noise: f64,
    /// How the networks are computed: the encoder's convolutions (precision
    /// and kernels) and every dense layer (kernels); the decoder's
    /// transposed convolutions always run our CPU kernels (fp32). fp32 on
    /// the fast kernels by default (and in configs written before it
    /// existed).
    pub compute: Compute,
}

impl Default for DreamerConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            cnn_depth: 32,
            deter_size: 200,
            stoch_size: 30,
            hidden_size: 200,
            min_latent_std: 0.1,
            units: 400,
            reward_layers: 2,
            value_layers: 3,
            actor_layers: 4,
            actor_mean_scale: 5.0,
            actor_init_std: 5.0,
            actor_min_std: 1e-4,
            actor_mode_samples: 100,
            free_nats: 3.0,
            kl_scale: 1.0,
            horizon: 15,
            discount: 0.99,
            lambda: 0.95,
            model_lr: 6e-4,
            value_lr: 8e-5,
            actor_lr: 8e-5,
            adam_eps: 1e-7,
            grad_clip: 100.0,
            expl_noise: 0.3,
            compute: Compute::default(),
        }
    }
}

impl DreamerConfig {
    /// Check every value; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(DreamerError::Config(format!("`{field}` {why}")));
        if self.image_size != 64 {
            // The encoder (64 → 31 → 14 → 6 → 2) and decoder (1 → 5 → 13 →
            // 30 → 64) are built for 64×64 frames.
            return bad(
                "image_size",
                "must be 64 (the conv encoder and decoder are sized for it)",
            );
        }
        for (f, v) in [
            ("cnn_depth", self.cnn_depth),
            ("deter_size", self.deter_size),
            ("stoch_size", self.stoch_size),
            ("hidden_size", self.hidden_size),
            ("units", self.units),
            ("horizon", self.horizon),
            ("actor_mode_samples", self.actor_mode_samples),
        ] {
            if v == 0 {
                return bad(f, "must be at least 1");
            }
        }
        if self.horizon < 2 {
            return bad(
                "horizon",
                "must be at least 2 (returns need a bootstrap state)",
            );
        }
        // Upper bounds: far above any Dreamer, low enough that a hostile or
        // mistyped file cannot ask for networks no memory holds.
        for (f, v, max) in [
            ("cnn_depth", self.cnn_depth, 1 << 10),
            ("deter_size", self.deter_size, 1 << 14),
            ("stoch_size", self.stoch_size, 1 << 14),
            ("hidden_size", self.hidden_size, 1 << 14),
            ("units", self.units, 1 << 14),
            ("horizon", self.horizon, 1 << 12),
            ("actor_mode_samples", self.actor_mode_samples, 1 << 14),
        ] {
            if v > max {
                return Err(DreamerError::Config(format!(
                    "`{f}` is {v}, more than the {max} this build allows"
                )));
            }
        }
        for (f, v) in [
            ("min_latent_std", self.min_latent_std),
            ("actor_mean_scale", self.actor_mean_scale),
            ("actor_init_std", self.actor_init_std),
            ("actor_min_std", self.actor_min_std),
            ("grad_clip", self.grad_clip),
            ("adam_eps", self.adam_eps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(f, "must be positive and finite");
            }
        }
        for (f, v) in [
            ("free_nats", self.free_nats),
            ("kl_scale", self.kl_scale),
            ("model_lr", self.model_lr),
            ("value_lr", self.value_lr),
            ("actor_lr", self.actor_lr),
            ("expl_noise", self.expl_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, "must be finite and not negative");
            }
        }
        for (f, v) in [("discount", self.discount), ("lambda", self.lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(f, "must lie in [0, 1]");
            }
        }
        Ok(())
    }

    /// Size of the model state the heads see: stochastic + deterministic.
    pub fn feature_size(&self) -> usize {
        self.stoch_size + self.deter_size
    }
}

/// Replay, data collection, training schedule, evaluation and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DreamerTrainConfig {
    /// Env steps of training.
    pub env_steps: u64,
    /// Each action is repeated this many env steps (2 on every task).
    pub action_repeat: u64,
    /// Env steps of uniformly random actions before the first training (5,000).
    pub prefill_env_steps: u64,
    /// Train every this many env steps once the prefill is done (1,000).
    pub train_every_env_steps: u64,
    /// Training steps each time (100).
    pub train_steps: u64,
    /// Sequences per training batch (50).
    pub batch_size: usize,
    /// Observations per sequence (50).
    pub batch_length: usize,
    /// Evaluate every this many env steps (0: never).
    pub eval_every_env_steps: u64,
    /// Deterministic episodes per evaluation.
    pub eval_episodes: usize,
    /// Checkpoint at the first episode end after every this many env steps (0: never).
    pub checkpoint_every_env_steps: u64,
    /// Include the replay in checkpoints (needed for an exact resume).
    pub checkpoint_replay: bool,
    /// Seed of every random stream (networks, noise, replay sampling, env).
    pub seed: u64,
}

impl Default for DreamerTrainConfig {
    fn default() -> Self {
        Self {
            env_steps: 100_000,
            action_repeat: 2,
            prefill_env_steps: 5_000,
            train_every_env_steps: 1_000,
            train_steps: 100,
            batch_size: 50,
            batch_length: 50,
            eval_every_env_steps: 5_000,
            eval_episodes: 10,
            checkpoint_every_env_steps: 10_000,
            checkpoint_replay: true,
            seed: 1,
        }
    }
}

impl DreamerTrainConfig {
    /// Check every value; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(DreamerError::Config(format!("`{field}` {why}")));
        if self.action_repeat == 0 {
            return bad("action_repeat", "must be at least 1");
        }
        if self.train_every_env_steps == 0 {
            return bad("train_every_env_steps", "must be at least 1");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1");
        }
        if self.batch_length < 2 {
            return bad("batch_length", "must be at least 2");
        }
        for (f, v) in [
            ("batch_size", self.batch_size),
            ("batch_length", self.batch_length),
        ] {
            if v > 1 << 14 {
                return Err(DreamerError::Config(format!(
                    "`{f}` is {v}, more than the {} this build allows",
                    1 << 14
                )));
            }
        }
        if self.eval_every_env_steps > 0 && self.eval_episodes == 0 {
            return bad("eval_episodes", "must be at least 1 when evaluating");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_name_their_field() {
        DreamerConfig::default().validate().unwrap();
        DreamerTrainConfig::default().validate().unwrap();
        let e = DreamerConfig {
            lambda: 1.5,
            ..DreamerConfig::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("`lambda`"), "{e}");
        let e = DreamerConfig {
            image_size: 84,
            ..DreamerConfig::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("`image_size`"), "{e}");
        let e = DreamerTrainConfig {
            batch_length: 1,
            ..DreamerTrainConfig::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("`batch_length`"), "{e}");
        // RON round trip, and unknown fields are refused.
        let s = ron::to_string(&DreamerConfig::default()).unwrap();
        assert_eq!(
            ron::from_str::<DreamerConfig>(&s).unwrap(),
            DreamerConfig::default()
        );
        assert!(ron::from_str::<DreamerConfig>("(horizon: 15, nope: 1)").is_err());
    }
}
