//! Typed configuration of the SAC agent ([`SacConfig`], with DrQ's
//! [`AugmentedCopies`] and the [`SacConfig::drq`] preset) and of the training
//! loop ([`TrainConfig`]); defaults are the paper's Table 1 and RAD's code
//! (docs/sac.md lists them with their sources). Every constant used by the agent and
//! the loop lives here.

use rlatte_encoder::{EncoderConfig, PixelEncoderConfig};
use rlatte_nn::kernels::Compute;
use rlatte_nn::AdamConfig;
use serde::{Deserialize, Serialize};

use crate::augment::Augmentation;
use crate::error::{Result, SacError};
use crate::replay::ReplayConfig;

/// What the agent observes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum ObservationConfig {
    /// Stacked RGB frames through a conv encoder (SAC:Pixel, R-LAtte, ablations).
    Pixels(PixelObservationConfig),
    /// The flattened state vector, fed to the actor and Q MLPs directly (SAC:State).
    State,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        ObservationConfig::Pixels(PixelObservationConfig::default())
    }
}

/// Pixel observation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct PixelObservationConfig {
    /// The encoder (R-LAtte full by default).
    pub encoder: EncoderConfig,
    /// Augmentation of sampled batches (none for the paper's runs).
    pub augmentation: Augmentation,
}

/// The entropy the temperature is tuned towards.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub enum TargetEntropy {
    /// −|A| (RAD, SAC).
    #[default]
    NegActionDim,
    /// A fixed value.
    Value(f64),
}

/// Most augmented copies of either kind: every copy is one more encoder
/// forward (and, for critic copies, backward) over the whole batch, with its
/// activations kept for the backward pass (about 100 MB per copy for the
/// pixel encoder at 84×84 and batch 128), so larger values mostly exhaust
/// memory; DrQ itself uses 2.
pub const MAX_AUGMENTED_COPIES: usize = 8;

/// Largest width of a hidden layer, a feature vector or a convolution's
/// filter count (the paper uses 1024, 50 and 32): a configuration read from
/// a file must not ask for networks that cannot be allocated.
pub const MAX_LAYER_WIDTH: usize = 8192;
/// Most hidden layers of an MLP or convolutions of an encoder.
pub const MAX_LAYERS: usize = 16;
/// Largest batch size (sampled batches are held in memory, several copies).
pub const MAX_BATCH_SIZE: usize = 1 << 14;

/// DrQ's augmented copies (K target copies, M critic copies); 1 and 1 is plain SAC / RAD.
///
/// With K target copies the bootstrap target is the mean over K independently
/// augmented copies of the next observation (each with its own a' ~ π(·|s'));
/// with M critic copies the critic loss is the sum over M independently
/// augmented copies of the observation, all regressed on that same target
/// (Kostrikov, Yarats and Fergus 2020, "Image Augmentation Is All You Need",
/// Algorithm 1). The actor and temperature use the first observation copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentedCopies {
    /// K: augmented copies of the next observation averaged in the target (DrQ: 2).
    pub target: usize,
    /// M: augmented copies of the observation summed in the critic loss (DrQ: 2).
    pub critic: usize,
}

impl Default for AugmentedCopies {
    /// One copy of each: plain SAC (RAD when the augmentation is random).
    fn default() -> Self {
        Self {
            target: 1,
            critic: 1,
        }
    }
}

impl AugmentedCopies {
    /// DrQ's K = 2, M = 2 (the paper's Section 4 and its reference code).
    pub const DRQ: Self = Self {
        target: 2,
        critic: 2,
    };

    /// True when both counts are 1 (plain SAC / RAD).
    pub fn is_single(&self) -> bool {
        self.target == 1 && self.critic == 1
    }
}

/// Hyperparameters of the SAC agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Pixels (with encoder and augmentation) or state.
    pub observation: ObservationConfig,
    /// Hidden widths of the actor and Q MLPs (Table 1: 1024, 1024).
    pub hidden_dims: Vec<usize>,
    /// Discount γ (0.99).
    pub discount: f64,
    /// Initial temperature α (0.1).
    pub init_temperature: f64,
    /// Target entropy for the temperature loss.
    pub target_entropy: TargetEntropy,
    /// Adam of the critic, encoder trunk and head included (lr 1e-3, betas 0.9/0.999).
    pub critic_optimizer: AdamConfig,
    /// Adam of the actor head and MLP (lr 1e-3, betas 0.9/0.999).
    pub actor_optimizer: AdamConfig,
    /// Adam of log α (lr 1e-4, betas 0.5/0.999).
    pub alpha_optimizer: AdamConfig,
    /// Polyak rate of the target Q networks (0.01).
    pub critic_tau: f64,
    /// Polyak rate of the target encoder (0.05).
    pub encoder_tau: f64,
    /// Update the actor and α every this many updates (2).
    pub actor_update_every: u64,
    /// Polyak-update the target critic every this many updates (2).
    pub target_update_every: u64,
    /// Batch size (128).
    pub batch_size: usize,
    /// The actor update reuses the detached trunk features of `obs` computed
    /// for the critic update of the same batch, i.e. from the trunk weights
    /// *before* the critic step (saves one conv forward per actor update;
    /// RAD recomputes them after the critic step, which is the default `false`).
    pub actor_reuses_critic_trunk: bool,
    /// DrQ's K target and M critic copies of each sampled observation (1 and
    /// 1, plain SAC, by default; more than 1 needs pixels with a random
    /// augmentation).
    pub copies: AugmentedCopies,
    /// How every network of the agent is computed: the convolutions'
    /// precision and the kernels (fp32 on the fast kernels by default). Not a
    /// hyperparameter of the algorithm: handed to the encoders, actor and
    /// critics when they are built, like the dtype and device of a
    /// `VarBuilder`. (Absent in configs written before it existed: fp32.)
    pub compute: Compute,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            observation: ObservationConfig::default(),
            hidden_dims: vec![1024, 1024],
            discount: 0.99,
            init_temperature: 0.1,
            target_entropy: TargetEntropy::NegActionDim,
            critic_optimizer: AdamConfig {
                lr: 1e-3,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
            },
            actor_optimizer: AdamConfig {
                lr: 1e-3,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
            },
            alpha_optimizer: AdamConfig {
                lr: 1e-4,
                beta1: 0.5,
                beta2: 0.999,
                eps: 1e-8,
            },
            critic_tau: 0.01,
            encoder_tau: 0.05,
            actor_update_every: 2,
            target_update_every: 2,
            batch_size: 128,
            actor_reuses_critic_trunk: false,
            copies: AugmentedCopies::default(),
            compute: Compute::default(),
        }
    }
}

impl SacConfig {
    /// SAC:State with the paper's constants.
    pub fn state() -> Self {
        Self {
            observation: ObservationConfig::State,
            ..Self::default()
        }
    }

    /// DrQ's agent (Kostrikov, Yarats and Fergus 2020): SAC on the SAC-AE
    /// pixel encoder with random shifts, K = 2 target and M = 2 critic copies.
    ///
    /// Sources: the paper's hyperparameter table (Appendix) and its reference
    /// code's `config.yaml` / `drq.py` (github.com/denisyarats/drq):
    /// - encoder: 4 conv layers of 32 3×3 filters (stride 2, then 1), head
    ///   Linear → 50 → LayerNorm → **tanh** (DrQ's `Encoder` applies tanh,
    ///   unlike RAD's `output_logits=True`);
    /// - augmentation: random shift, replicate-pad 4 then random crop back to
    ///   84×84 (`image_pad: 4`);
    /// - copies: K = 2, M = 2 (the paper's Section 4; the code's `obs_aug`,
    ///   `next_obs_aug`);
    /// - actor and Q MLPs: 2 hidden layers of 1024 (`hidden_dim: 1024`,
    ///   `hidden_depth: 2`), log σ bounds [−10, 2] (fixed in the policy);
    /// - Adam lr 1e-3 for actor, critic *and* log α (`lr: 1e-3`, one `lr` for
    ///   all three optimizers), torch's default betas (0.9, 0.999) for all three,
    ///   log α included (RAD's α uses betas (0.5, 0.999) and lr 1e-4);
    /// - initial temperature 0.1, target entropy −|A|, discount 0.99;
    /// - critic_tau 0.01 for the target Q networks and encoder_tau 0.05 for
    ///   the target encoder (the paper's table; its code averages the whole
    ///   critic, encoder included, at `critic_tau: 0.01`);
    /// - actor and target updates every 2 updates (`actor_update_frequency: 2`,
    ///   `critic_target_update_frequency: 2`);
    /// - batch size 128: the code's default; the paper's results used 512
    ///   (the code's comment asks for 512 to reproduce them). We keep 128
    ///   so an update fits a 2-core CPU's time budget.
    ///
    /// Action repeat, frame stack (3) and replay size (100k) are
    /// [`TrainConfig`]'s.
    pub fn drq() -> Self {
        let adam = AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        Self {
            observation: ObservationConfig::Pixels(PixelObservationConfig {
                encoder: EncoderConfig::Pixel(PixelEncoderConfig {
                    num_filters: 32,
                    num_layers: 4,
                    feature_dim: 50,
                    tanh: true,
                }),
                augmentation: Augmentation::DRQ_SHIFT,
            }),
            hidden_dims: vec![1024, 1024],
            discount: 0.99,
            init_temperature: 0.1,
            target_entropy: TargetEntropy::NegActionDim,
            critic_optimizer: adam,
            actor_optimizer: adam,
            alpha_optimizer: adam,
            critic_tau: 0.01,
            encoder_tau: 0.05,
            actor_update_every: 2,
            target_update_every: 2,
            batch_size: 128,
            actor_reuses_critic_trunk: false,
            copies: AugmentedCopies::DRQ,
            compute: Compute::default(),
        }
    }

    /// Check ranges; called by the agent's constructor. The first of
    /// [`SacConfig::issues`] as an error.
    pub fn validate(&self) -> Result<()> {
        first_issue(self.issues())
    }

    /// Every impossible value, each with its field (`batch_size`,
    /// `critic_optimizer.lr`, `copies.target`, …): the one set of rules a
    /// caller locates in its own files (the CLI adds file, line and column).
    pub fn issues(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        let mut check = |ok: bool, field: &str, message: String| {
            if !ok {
                v.push(ConfigIssue::new(field, message));
            }
        };
        check(
            (0.0..=1.0).contains(&self.discount),
            "discount",
            format!("must be in [0, 1], got {}", self.discount),
        );
        check(
            self.init_temperature > 0.0 && self.init_temperature.is_finite(),
            "init_temperature",
            format!("must be above 0, got {}", self.init_temperature),
        );
        for (name, tau) in [
            ("critic_tau", self.critic_tau),
            ("encoder_tau", self.encoder_tau),
        ] {
            check(
                (0.0..=1.0).contains(&tau),
                name,
                format!("must be in [0, 1], got {tau}"),
            );
        }
        for (name, every) in [
            ("actor_update_every", self.actor_update_every),
            ("target_update_every", self.target_update_every),
        ] {
            check(every > 0, name, "must be at least 1".into());
        }
        check(
            (1..=MAX_BATCH_SIZE).contains(&self.batch_size),
            "batch_size",
            format!("must be in 1..={MAX_BATCH_SIZE}, got {}", self.batch_size),
        );
        check(
            !self.hidden_dims.contains(&0),
            "hidden_dims",
            "must not contain 0".into(),
        );
        check(
            self.hidden_dims.len() <= MAX_LAYERS
                && self.hidden_dims.iter().all(|&d| d <= MAX_LAYER_WIDTH),
            "hidden_dims",
            format!(
                "must hold at most {MAX_LAYERS} widths of at most {MAX_LAYER_WIDTH}, got {:?}",
                self.hidden_dims
            ),
        );
        for (name, lr) in [
            ("critic_optimizer.lr", self.critic_optimizer.lr),
            ("actor_optimizer.lr", self.actor_optimizer.lr),
            ("alpha_optimizer.lr", self.alpha_optimizer.lr),
        ] {
            check(
                lr >= 0.0 && lr.is_finite(),
                name,
                format!("must be finite and at least 0 (0 freezes the group), got {lr}"),
            );
        }
        if let ObservationConfig::Pixels(p) = &self.observation {
            let (widths, layers) = match p.encoder {
                EncoderConfig::Pixel(c) => ([c.num_filters, c.feature_dim, 1], c.num_layers),
                EncoderConfig::RLatte(c) => (
                    [c.num_filters, c.feature_dim, c.frame_filters],
                    c.num_layers,
                ),
            };
            // zeros are the encoder's to report
            check(
                widths.iter().all(|&w| w <= MAX_LAYER_WIDTH) && layers <= MAX_LAYERS,
                "observation.encoder",
                format!(
                    "{:?}: filters and feature_dim must be at most {MAX_LAYER_WIDTH}, \
                     num_layers at most {MAX_LAYERS}",
                    p.encoder
                ),
            );
        }
        v.extend(self.copies_issues());
        v
    }

    /// `copies`: each count in `1..=MAX_AUGMENTED_COPIES`, and more than one
    /// copy only of pixels under a random augmentation (otherwise every copy
    /// would be the same observation).
    fn copies_issues(&self) -> Vec<ConfigIssue> {
        let AugmentedCopies { target, critic } = self.copies;
        let mut v = Vec::new();
        for (name, n) in [("copies.target", target), ("copies.critic", critic)] {
            if !(1..=MAX_AUGMENTED_COPIES).contains(&n) {
                v.push(ConfigIssue::new(
                    name,
                    format!(
                        "must be in 1..={MAX_AUGMENTED_COPIES}, got {n} \
                         (1 is plain SAC; each copy costs a full encoder pass and its activations)"
                    ),
                ));
            }
        }
        if !v.is_empty() || self.copies.is_single() {
            return v;
        }
        let which = format!("(copies.target = {target}, copies.critic = {critic})");
        let identical = |with: &str| {
            ConfigIssue::new(
                "copies",
                format!(
                    "> 1 need a random augmentation; \
                     with `{with}` the copies would be identical {which}"
                ),
            )
        };
        match &self.observation {
            ObservationConfig::State => v.push(ConfigIssue::new(
                "copies",
                format!(
                    "> 1 need pixel observations with a random augmentation; \
                     with `observation: State` the copies would be identical {which}"
                ),
            )),
            ObservationConfig::Pixels(p) => match p.augmentation {
                Augmentation::None => v.push(identical("augmentation: None")),
                Augmentation::Shift { pad: 0 } => v.push(identical("augmentation: Shift(pad: 0)")),
                Augmentation::Shift { .. } | Augmentation::Crop { .. } => {}
            },
        }
        v
    }
}

/// One impossible value of a configuration: the dotted path of its field,
/// relative to the config checked (`batch_size`, `replay.capacity`), and what
/// is wrong. Shown as `<field> <message>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigIssue {
    /// Dotted field path.
    pub field: String,
    /// What is wrong and what to do.
    pub message: String,
}

impl ConfigIssue {
    /// An issue of `field`.
    pub fn new(field: &str, message: String) -> Self {
        Self {
            field: field.to_string(),
            message,
        }
    }

    /// The same issue seen from a config holding this one at `prefix`.
    pub fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

impl std::fmt::Display for ConfigIssue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.field, self.message)
    }
}

/// `Ok` without issues, else the first as [`SacError::Config`].
fn first_issue(issues: Vec<ConfigIssue>) -> Result<()> {
    match issues.into_iter().next() {
        None => Ok(()),
        Some(i) => Err(SacError::Config(i.to_string())),
    }
}

/// Settings of the training loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Seed of everything random in the run (networks, noise, replay sampling, episode seeds).
    pub seed: u64,
    /// Budget in env steps (agent steps × action repeat).
    pub total_env_steps: u64,
    /// Action repeat of the env stack (used for step accounting only; the env repeats).
    pub action_repeat: u64,
    /// Agent steps of uniform random actions before updates start (1000).
    pub init_steps: u64,
    /// Updates per agent step once updates start (1).
    pub updates_per_step: u64,
    /// Evaluate every this many agent steps (1000; 2500 for cartpole swingup).
    /// Step 0 is evaluated too, and the end of the run.
    pub eval_every_agent_steps: u64,
    /// Evaluation episodes, deterministic action (10).
    pub eval_episodes: usize,
    /// Checkpoint at the first episode end after every this many agent steps
    /// (`None`: only at the end of the run).
    pub checkpoint_every_agent_steps: Option<u64>,
    /// Put the replay buffer in checkpoints (needed for an exact resume).
    pub checkpoint_replay: bool,
    /// Replay buffer size and frame stack.
    pub replay: ReplayConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            total_env_steps: 500_000,
            action_repeat: 1,
            init_steps: 1000,
            updates_per_step: 1,
            eval_every_agent_steps: 1000,
            eval_episodes: 10,
            checkpoint_every_agent_steps: None,
            checkpoint_replay: true,
            replay: ReplayConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Check ranges; called by the trainer's constructor. The first of
    /// [`TrainConfig::issues`] as an error.
    pub fn validate(&self) -> Result<()> {
        first_issue(self.issues())
    }

    /// Every impossible value, each with its field (see [`ConfigIssue`]).
    pub fn issues(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        for (name, n) in [
            ("total_env_steps", self.total_env_steps),
            ("action_repeat", self.action_repeat),
            ("updates_per_step", self.updates_per_step),
            ("eval_every_agent_steps", self.eval_every_agent_steps),
            ("eval_episodes", self.eval_episodes as u64),
        ] {
            if n == 0 {
                v.push(ConfigIssue::new(name, "must be at least 1".into()));
            }
        }
        if self.checkpoint_every_agent_steps == Some(0) {
            v.push(ConfigIssue::new(
                "checkpoint_every_agent_steps",
                "must be at least 1, or None".into(),
            ));
        }
        v.extend(self.replay.issues().into_iter().map(|i| i.within("replay")));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_issue_is_reported_with_its_field() {
        assert!(SacConfig::default().issues().is_empty());
        assert!(TrainConfig::default().issues().is_empty());
        let mut s = SacConfig {
            batch_size: 0,
            discount: 1.5,
            actor_update_every: 0,
            ..SacConfig::default()
        };
        s.critic_optimizer.lr = f64::NAN;
        let fields: Vec<String> = s.issues().into_iter().map(|i| i.field).collect();
        assert_eq!(
            fields,
            [
                "discount",
                "actor_update_every",
                "batch_size",
                "critic_optimizer.lr"
            ]
        );
        // validate reports the first, with its field
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("discount must be in [0, 1], got 1.5"), "{e}");
        // a frozen group (lr 0) is allowed
        s = SacConfig::default();
        s.actor_optimizer.lr = 0.0;
        assert!(s.issues().is_empty());

        let mut t = TrainConfig {
            eval_episodes: 0,
            checkpoint_every_agent_steps: Some(0),
            ..TrainConfig::default()
        };
        t.replay.frame_stack = 0;
        let fields: Vec<String> = t.issues().into_iter().map(|i| i.field).collect();
        assert_eq!(
            fields,
            [
                "eval_episodes",
                "checkpoint_every_agent_steps",
                "replay.frame_stack"
            ]
        );
        assert_eq!(
            t.issues()[2].clone().within("train").to_string(),
            format!(
                "train.replay.frame_stack must be in 1..={}, got 0",
                crate::replay::MAX_FRAME_STACK
            )
        );
    }
}
