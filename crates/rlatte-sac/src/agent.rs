//! [`SacAgent`]: actor, twin critic, target critic and learned temperature,
//! their parameter groups and optimizers, `act` and `update` exactly as RAD
//! runs SAC (see docs/sac.md), with DrQ's regularisation
//! (Kostrikov, Yarats and Fergus 2020) when [`SacConfig::copies`] asks for
//! more than one augmented copy: the target averaged over K copies of the next
//! observation, the critic loss summed over M copies of the observation.
//!
//! Parameter groups: `critic` (encoder trunk + head + Q1 + Q2, one Adam),
//! `actor` (its encoder head + MLP, one Adam; the trunk variables live in the
//! critic group and are shared), `alpha` (`log_alpha`, one Adam) and `target`
//! (a full copy of the critic, never optimised, Polyak-averaged by name).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::Init;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_envs::PixelShape;
use rlatte_nn::squashed_gaussian::standard_normal;
use rlatte_nn::{soft_update_filtered, soft_update_prefix, Adam, ParamGroup};
use serde::{Deserialize, Serialize};

use crate::actor::Actor;
use crate::augment::{Augmentation, BatchShape};
use crate::config::{ObservationConfig, SacConfig, TargetEntropy};
use crate::critic::Critic;
use crate::error::{Result, SacError};
use crate::metrics::UpdateMetrics;
use crate::replay::SampleBuffers;
use crate::rng::RngState;

/// What an observation looks like: to the agent, as stored in the replay
/// ([`SacAgent::new`]), or to its networks, after augmentation or cropping
/// ([`SacAgent::network_obs`], [`Critic::new`](crate::critic::Critic::new)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AgentObsSpec {
    /// Stacked frames of this shape (`3k × H × W`; as stored, before
    /// augmentation or cropping, for the agent; after them for its networks).
    Pixels(PixelShape),
    /// A state vector of this length.
    State(usize),
}

/// One observation handed to [`SacAgent::act`].
#[derive(Debug, Clone, Copy)]
pub enum ObsRef<'a> {
    /// Stacked u8 frames, channels-first, oldest frame first.
    Pixels(&'a [u8]),
    /// State vector.
    State(&'a [f32]),
}

/// A training batch as tensors (observations already augmented).
///
/// `obs` and `next_obs` are the first augmented copies; DrQ's further copies
/// (drawn independently, each sample with its own shifts) are in `obs_extra`
/// and `next_obs_extra`, empty for plain SAC / RAD.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, 3k, h, w]` raw pixels 0..=255 (`u8` from [`SacAgent::make_batch`];
    /// f32 works too) or `[B, state_dim]`. The first observation copy: the
    /// one the actor and temperature update see.
    pub obs: Tensor,
    /// `[B, A]`.
    pub action: Tensor,
    /// `[B, 1]`.
    pub reward: Tensor,
    /// Same layout as `obs`. The first next-observation copy.
    pub next_obs: Tensor,
    /// `[B, 1]`, 1 − terminated.
    pub not_terminated: Tensor,
    /// The M − 1 further augmented copies of the observation (DrQ's critic
    /// copies, [`crate::config::AugmentedCopies::critic`]), each laid out as
    /// `obs`; empty for plain SAC.
    pub obs_extra: Vec<Tensor>,
    /// The K − 1 further augmented copies of the next observation (DrQ's
    /// target copies, [`crate::config::AugmentedCopies::target`]), each laid
    /// out as `next_obs`; empty for plain SAC.
    pub next_obs_extra: Vec<Tensor>,
}

impl Batch {
    /// All observation copies, `obs` first.
    pub fn obs_copies(&self) -> impl Iterator<Item = &Tensor> {
        std::iter::once(&self.obs).chain(&self.obs_extra)
    }

    /// All next-observation copies, `next_obs` first.
    pub fn next_obs_copies(&self) -> impl Iterator<Item = &Tensor> {
        std::iter::once(&self.next_obs).chain(&self.next_obs_extra)
    }

    /// Every copy must have the dims of the first one.
    fn check_copies(&self) -> Result<()> {
        for (what, first, extra) in [
            ("obs_extra", &self.obs, &self.obs_extra),
            ("next_obs_extra", &self.next_obs, &self.next_obs_extra),
        ] {
            if let Some((i, t)) = extra
                .iter()
                .enumerate()
                .find(|(_, t)| t.dims() != first.dims())
            {
                return Err(SacError::Input(format!(
                    "batch {what}[{i}] has dims {:?}, the first copy {:?}",
                    t.dims(),
                    first.dims()
                )));
            }
        }
        Ok(())
    }
}

/// The critic loss and its parts.
#[derive(Debug, Clone)]
pub struct CriticTerms {
    /// Σ over the M observation copies s_i of MSE(Q1(s_i, a), y) +
    /// MSE(Q2(s_i, a), y), scalar (M = 1: MSE(Q1, y) + MSE(Q2, y)).
    pub loss: Tensor,
    /// Q1(s, a) of the first observation copy, `[B, 1]`.
    pub q1: Tensor,
    /// Q2(s, a) of the first observation copy, `[B, 1]`.
    pub q2: Tensor,
    /// Bootstrap target y (detached), the mean over the K next-observation
    /// copies of their targets, `[B, 1]`.
    pub target: Tensor,
    /// Critic trunk output of the first observation copy `obs` (with
    /// gradient), `[B, D]`.
    pub trunk_obs: Tensor,
}

/// The actor and temperature losses and their parts.
#[derive(Debug, Clone)]
pub struct ActorTerms {
    /// E[α·log π − min(Q1, Q2)], scalar (α detached).
    pub actor_loss: Tensor,
    /// E[α·(−log π − target_entropy)], scalar (log π detached).
    pub alpha_loss: Tensor,
    /// log π(a|s), `[B, 1]`.
    pub log_prob: Tensor,
}

/// Soft actor-critic agent.
pub struct SacAgent {
    cfg: SacConfig,
    obs_spec: AgentObsSpec,
    net_obs: AgentObsSpec,
    action_dim: usize,
    device: Device,
    critic_params: ParamGroup,
    actor_params: ParamGroup,
    target_params: ParamGroup,
    alpha_params: ParamGroup,
    critic: Critic,
    actor: Actor,
    target: Critic,
    log_alpha: Var,
    critic_opt: Adam,
    actor_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    updates: u64,
    noise_rng: ChaCha8Rng,
    aug_rng: ChaCha8Rng,
    aug_scratch: Vec<u8>,
}

impl std::fmt::Debug for SacAgent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SacAgent")
            .field("obs_spec", &self.obs_spec)
            .field("action_dim", &self.action_dim)
            .field("updates", &self.updates)
            .finish_non_exhaustive()
    }
}

/// Agent state that is not a tensor (for checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentMeta {
    /// Updates done.
    pub updates: u64,
    /// Policy-noise generator.
    pub noise_rng: RngState,
    /// Augmentation generator.
    pub aug_rng: RngState,
}

fn to_f32(t: &Tensor) -> Result<f32> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?[0])
}

fn check_finite(update: u64, quantity: &'static str, value: f32) -> Result<()> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(SacError::NonFinite {
            update,
            quantity,
            value,
        })
    }
}

impl SacAgent {
    /// Build every network from `seed` (the groups get distinct derived seeds).
    pub fn new(
        cfg: &SacConfig,
        obs_spec: AgentObsSpec,
        action_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        if action_dim == 0 {
            return Err(SacError::Config("action_dim must be >= 1".into()));
        }
        let net_obs = match (&cfg.observation, obs_spec) {
            (ObservationConfig::Pixels(p), AgentObsSpec::Pixels(s)) => {
                let (h, w) = p.augmentation.output_hw(s.height, s.width)?;
                if !cfg.copies.is_single() && (h, w) == (s.height, s.width) {
                    if let Augmentation::Crop { size } = p.augmentation {
                        return Err(SacError::Config(format!(
                            "copies > 1 need a random augmentation; `Crop(size: {size})` of \
                             {}x{} frames always crops the whole frame, so the copies \
                             would be identical",
                            s.height, s.width
                        )));
                    }
                }
                AgentObsSpec::Pixels(PixelShape {
                    channels: s.channels,
                    height: h,
                    width: w,
                })
            }
            (ObservationConfig::State, AgentObsSpec::State(d)) if d > 0 => AgentObsSpec::State(d),
            _ => {
                return Err(SacError::Config(format!(
                    "observation config {:?} does not fit observation {obs_spec:?}",
                    cfg.observation
                )))
            }
        };
        let group = |k: u64| ParamGroup::new(seed.wrapping_mul(4).wrapping_add(k), device);
        let critic_params = group(0);
        let actor_params = group(1);
        let target_params = group(2);
        let alpha_params = group(3);
        let critic = Critic::new(cfg, net_obs, action_dim, critic_params.vb())?;
        let actor = Actor::new(cfg, &critic, action_dim, actor_params.vb())?;
        let target = Critic::new(cfg, net_obs, action_dim, target_params.vb())?;
        target_params.copy_from(&critic_params)?;
        alpha_params
            .vb()
            .get_with_hints(1, "log_alpha", Init::Const(cfg.init_temperature.ln()))?;
        let log_alpha = alpha_params
            .get("log_alpha")
            .ok_or_else(|| SacError::Config("log_alpha was not created".into()))?;
        let critic_opt = Adam::new(&critic_params, cfg.critic_optimizer)?;
        let actor_opt = Adam::new(&actor_params, cfg.actor_optimizer)?;
        let alpha_opt = Adam::new(&alpha_params, cfg.alpha_optimizer)?;
        let target_entropy = match cfg.target_entropy {
            TargetEntropy::NegActionDim => -(action_dim as f64),
            TargetEntropy::Value(v) => v,
        };
        Ok(Self {
            cfg: cfg.clone(),
            obs_spec,
            net_obs,
            action_dim,
            device: device.clone(),
            critic_params,
            actor_params,
            target_params,
            alpha_params,
            critic,
            actor,
            target,
            log_alpha,
            critic_opt,
            actor_opt,
            alpha_opt,
            target_entropy,
            updates: 0,
            noise_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6e6f_6973_6500_0001),
            aug_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6175_6700_0000_0002),
            aug_scratch: Vec::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SacConfig {
        &self.cfg
    }

    /// The observation the agent takes.
    pub fn obs_spec(&self) -> AgentObsSpec {
        self.obs_spec
    }

    /// Action dimensions.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The target entropy (−|A| by default).
    pub fn target_entropy(&self) -> f64 {
        self.target_entropy
    }

    /// Current temperature α = exp(log α).
    pub fn alpha(&self) -> Result<f32> {
        to_f32(&self.log_alpha.as_tensor().exp()?)
    }

    /// The critic group (encoder trunk + head, Q1, Q2).
    pub fn critic_params(&self) -> &ParamGroup {
        &self.critic_params
    }

    /// The actor group (its encoder head and MLP).
    pub fn actor_params(&self) -> &ParamGroup {
        &self.actor_params
    }

    /// The target critic group.
    pub fn target_params(&self) -> &ParamGroup {
        &self.target_params
    }

    /// The temperature group (`log_alpha`).
    pub fn alpha_params(&self) -> &ParamGroup {
        &self.alpha_params
    }

    /// The critic.
    pub fn critic(&self) -> &Critic {
        &self.critic
    }

    /// The actor.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The target critic.
    pub fn target_critic(&self) -> &Critic {
        &self.target
    }

    fn augmentation(&self) -> Augmentation {
        match &self.cfg.observation {
            ObservationConfig::Pixels(p) => p.augmentation,
            ObservationConfig::State => Augmentation::None,
        }
    }

    /// The action for one observation: `tanh(μ)` when `deterministic`, else a
    /// sample. Pixels get the evaluation transform (centre crop for `Crop`).
    ///
    /// Runs on a rayon worker ([`rlatte_nn::kernels::on_workers`]): the
    /// batch-1 kernels' parallel regions then fork from a thread that stays
    /// awake. The numbers are the same as on the calling thread.
    pub fn act(&mut self, obs: ObsRef<'_>, deterministic: bool) -> Result<Vec<f32>> {
        rlatte_nn::kernels::on_workers(|| self.act_here(obs, deterministic))
    }

    /// [`Self::act`] on the calling thread.
    fn act_here(&mut self, obs: ObsRef<'_>, deterministic: bool) -> Result<Vec<f32>> {
        let x = match (obs, self.obs_spec) {
            (ObsRef::Pixels(px), AgentObsSpec::Pixels(s)) => {
                let shape = BatchShape::new(1, s);
                let mut out = std::mem::take(&mut self.aug_scratch);
                let o = self.augmentation().apply_eval(px, shape, &mut out)?;
                // raw u8: the encoder's first conv reads pixels directly
                let o = o.sample;
                let t = Tensor::from_slice(&out, (1, o.channels, o.height, o.width), &self.device)?;
                self.aug_scratch = out;
                t
            }
            (ObsRef::State(st), AgentObsSpec::State(d)) => {
                if st.len() != d {
                    return Err(SacError::Input(format!(
                        "state has {} values, agent expects {d}",
                        st.len()
                    )));
                }
                Tensor::from_slice(st, (1, d), &self.device)?
            }
            _ => {
                return Err(SacError::Input(
                    "observation kind does not match the agent".into(),
                ))
            }
        };
        let dist = self.actor.dist(&x)?;
        let a = if deterministic {
            dist.mode()?
        } else {
            dist.sample(&mut self.noise_rng)?.action
        };
        Ok(a.flatten_all()?.to_vec1::<f32>()?)
    }

    fn pixels_tensor(&mut self, px: &[u8], batch: usize, s: PixelShape) -> Result<Tensor> {
        let shape = BatchShape::new(batch, s);
        let mut out = std::mem::take(&mut self.aug_scratch);
        let aug = self.augmentation();
        let o = aug.apply_train(px, shape, &mut self.aug_rng, &mut out)?;
        // raw u8 (a quarter of an f32 batch): the encoder's first conv reads
        // the pixels directly, converting each sample as it phase-splits it
        let t = Tensor::from_slice(
            &out,
            (batch, o.sample.channels, o.sample.height, o.sample.width),
            &self.device,
        )?;
        self.aug_scratch = out;
        Ok(t)
    }

    /// Turn sampled host buffers into a [`Batch`], augmenting observations and
    /// next observations independently (as RAD and DrQ do). With DrQ's
    /// copies ([`SacConfig::copies`]) every further copy is augmented
    /// independently too, each sample with its own offsets, all from the
    /// agent's augmentation generator, drawn in the order `obs`, `next_obs`,
    /// `obs_extra…`, `next_obs_extra…` (one copy of each: the draws of plain SAC).
    pub fn make_batch(&mut self, s: &SampleBuffers) -> Result<Batch> {
        let b = s.batch;
        let (mut obs_extra, mut next_obs_extra) = (Vec::new(), Vec::new());
        let (obs, next_obs) = match self.obs_spec {
            AgentObsSpec::Pixels(p) => {
                let obs = self.pixels_tensor(&s.obs_pixels, b, p)?;
                let next_obs = self.pixels_tensor(&s.next_pixels, b, p)?;
                for _ in 1..self.cfg.copies.critic {
                    obs_extra.push(self.pixels_tensor(&s.obs_pixels, b, p)?);
                }
                for _ in 1..self.cfg.copies.target {
                    next_obs_extra.push(self.pixels_tensor(&s.next_pixels, b, p)?);
                }
                (obs, next_obs)
            }
            AgentObsSpec::State(d) => {
                if s.obs_state.len() != b * d {
                    return Err(SacError::Input(format!(
                        "sampled states have {} values, need {}",
                        s.obs_state.len(),
                        b * d
                    )));
                }
                (
                    Tensor::from_slice(&s.obs_state, (b, d), &self.device)?,
                    Tensor::from_slice(&s.next_state, (b, d), &self.device)?,
                )
            }
        };
        if s.action.len() != b * self.action_dim {
            return Err(SacError::Input(
                "sampled actions have the wrong length".into(),
            ));
        }
        Ok(Batch {
            obs,
            next_obs,
            action: Tensor::from_slice(&s.action, (b, self.action_dim), &self.device)?,
            reward: Tensor::from_slice(&s.reward, (b, 1), &self.device)?,
            not_terminated: Tensor::from_slice(&s.not_terminated, (b, 1), &self.device)?,
            obs_extra,
            next_obs_extra,
        })
    }

    /// The critic loss with the policy noise for a' ~ π(·|s') given
    /// explicitly: `next_noise` holds one `[B, A]` standard-normal tensor per
    /// next-observation copy (`1 + batch.next_obs_extra.len()` of them, else
    /// [`SacError::Input`]).
    ///
    /// For next-observation copy j, a'_j = the policy's sample at s'_j with
    /// `next_noise[j]` and y_j = r + γ·(1 − terminated)·(min(Q̄1, Q̄2)(s'_j,
    /// a'_j) − α·log π(a'_j|s'_j)); the target y is the mean of the y_j,
    /// detached. The loss is the sum over the observation copies s_i (`obs`,
    /// then `obs_extra`) of MSE(Q1(s_i, a), y) + MSE(Q2(s_i, a), y). With one
    /// copy of each this is plain SAC's loss, computed by the same ops.
    pub fn critic_terms(&self, batch: &Batch, next_noise: &[Tensor]) -> Result<CriticTerms> {
        let copies = 1 + batch.next_obs_extra.len();
        if next_noise.len() != copies {
            return Err(SacError::Input(format!(
                "{} next-action noise tensors for {copies} next-observation copies",
                next_noise.len()
            )));
        }
        batch.check_copies()?;
        let alpha = self.log_alpha.as_tensor().exp()?.detach();
        let mut target_sum: Option<Tensor> = None;
        for (next_obs, noise) in batch.next_obs_copies().zip(next_noise) {
            let y = self.copy_target(batch, next_obs, noise, &alpha)?;
            target_sum = Some(match target_sum {
                None => y,
                Some(sum) => (sum + y)?,
            });
        }
        let target =
            target_sum.ok_or_else(|| SacError::Input("no next-observation copy".into()))?;
        let target = if copies == 1 {
            target
        } else {
            (target / copies as f64)?.detach()
        };
        let trunk_obs = self.critic.encoder().trunk(&batch.obs)?;
        let (q1, q2) = self.critic.q_from_trunk(&trunk_obs, &batch.action)?;
        let mut loss =
            ((&q1 - &target)?.sqr()?.mean_all()? + (&q2 - &target)?.sqr()?.mean_all()?)?;
        for obs in &batch.obs_extra {
            let (q1_i, q2_i) = self.critic.q(obs, &batch.action)?;
            let loss_i =
                ((&q1_i - &target)?.sqr()?.mean_all()? + (&q2_i - &target)?.sqr()?.mean_all()?)?;
            loss = (loss + loss_i)?;
        }
        Ok(CriticTerms {
            loss,
            q1,
            q2,
            target,
            trunk_obs,
        })
    }

    /// One next-observation copy's detached target y_j = r + γ·(1 −
    /// terminated)·(min(Q̄1, Q̄2)(s'_j, a'_j) − α·log π(a'_j|s'_j)).
    fn copy_target(
        &self,
        batch: &Batch,
        next_obs: &Tensor,
        next_noise: &Tensor,
        alpha: &Tensor,
    ) -> Result<Tensor> {
        let trunk_next = self.critic.encoder().trunk(next_obs)?.detach();
        let next = self
            .actor
            .dist_from_trunk(&trunk_next)?
            .sample_with_noise(next_noise)?;
        let next_action = next.action.detach();
        let (tq1, tq2) = self.target.q(next_obs, &next_action)?;
        let target_v = (tq1.minimum(&tq2)? - next.log_prob.broadcast_mul(alpha)?)?;
        Ok((&batch.reward + (batch.not_terminated.mul(&target_v)? * self.cfg.discount)?)?.detach())
    }

    /// The actor and temperature losses from the critic's trunk output of `obs`
    /// (detached here: the actor loss never reaches the trunk) with the
    /// policy noise given explicitly (`[B, A]`).
    pub fn actor_terms(&self, trunk_obs: &Tensor, noise: &Tensor) -> Result<ActorTerms> {
        let trunk = trunk_obs.detach();
        let alpha = self.log_alpha.as_tensor().exp()?;
        let pi = self
            .actor
            .dist_from_trunk(&trunk)?
            .sample_with_noise(noise)?;
        let (q1, q2) = self.critic.q_from_trunk(&trunk, &pi.action)?;
        let actor_loss =
            (pi.log_prob.broadcast_mul(&alpha.detach())? - q1.minimum(&q2)?)?.mean_all()?;
        let gap = pi.log_prob.detach().affine(-1.0, -self.target_entropy)?;
        let alpha_loss = gap.broadcast_mul(&alpha)?.mean_all()?;
        Ok(ActorTerms {
            actor_loss,
            alpha_loss,
            log_prob: pi.log_prob,
        })
    }

    /// Trunk features of `obs` as the actor update sees them (critic trunk, current weights).
    pub fn trunk(&self, obs: &Tensor) -> Result<Tensor> {
        self.critic.encoder().trunk(obs)
    }

    fn noise(&mut self, batch: usize) -> Result<Tensor> {
        Ok(standard_normal(
            &[batch, self.action_dim],
            &self.device,
            &mut self.noise_rng,
        )?)
    }

    /// One SAC update: critic every call, actor and α every
    /// `actor_update_every`, target Polyak every `target_update_every`. A
    /// non-finite loss returns [`SacError::NonFinite`] before its optimizer steps.
    ///
    /// The batch must hold the configured copies (`copies.critic − 1` in
    /// `obs_extra`, `copies.target − 1` in `next_obs_extra`, as
    /// [`Self::make_batch`] gives), else [`SacError::Input`]. The policy noise
    /// is drawn as K next-action tensors (one per target copy, in copy order)
    /// and then the actor's; the actor and α see the first copy `obs`.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateMetrics> {
        let u = self.updates;
        let copies = self.cfg.copies;
        if batch.obs_extra.len() + 1 != copies.critic
            || batch.next_obs_extra.len() + 1 != copies.target
        {
            return Err(SacError::Input(format!(
                "batch has {} observation and {} next-observation copies, the agent's \
                 copies.critic = {} and copies.target = {} need as many (build it with \
                 `make_batch`)",
                batch.obs_extra.len() + 1,
                batch.next_obs_extra.len() + 1,
                copies.critic,
                copies.target
            )));
        }
        let b = batch.reward.dim(0)?;
        let alpha = self.alpha()?;
        let next_noise = (0..copies.target)
            .map(|_| self.noise(b))
            .collect::<Result<Vec<_>>>()?;
        let ct = self.critic_terms(batch, &next_noise)?;
        let critic_loss = to_f32(&ct.loss)?;
        check_finite(u, "critic_loss", critic_loss)?;
        self.critic_opt.backward_step(&ct.loss)?;
        let mut metrics = UpdateMetrics {
            update: u,
            critic_loss,
            q1_mean: to_f32(&ct.q1.mean_all()?)?,
            q2_mean: to_f32(&ct.q2.mean_all()?)?,
            target_q_mean: to_f32(&ct.target.mean_all()?)?,
            alpha,
            actor_loss: None,
            alpha_loss: None,
            entropy: None,
            target_updated: false,
            sigma_abs_mean: None,
        };
        if u.checked_rem(self.cfg.actor_update_every) == Some(0) {
            let trunk = if self.cfg.actor_reuses_critic_trunk {
                ct.trunk_obs.detach()
            } else {
                self.trunk(&batch.obs)?.detach()
            };
            let noise = self.noise(b)?;
            let at = self.actor_terms(&trunk, &noise)?;
            let actor_loss = to_f32(&at.actor_loss)?;
            check_finite(u, "actor_loss", actor_loss)?;
            let alpha_loss = to_f32(&at.alpha_loss)?;
            check_finite(u, "alpha_loss", alpha_loss)?;
            self.actor_opt.backward_step(&at.actor_loss)?;
            self.alpha_opt.backward_step(&at.alpha_loss)?;
            metrics.actor_loss = Some(actor_loss);
            metrics.alpha_loss = Some(alpha_loss);
            metrics.entropy = Some(-to_f32(&at.log_prob.mean_all()?)?);
        }
        if u.checked_rem(self.cfg.target_update_every) == Some(0) {
            self.soft_update_target()?;
            metrics.target_updated = true;
        }
        metrics.sigma_abs_mean = match self.critic.encoder().sigma() {
            Some(sigma) => Some(to_f32(&sigma.abs()?.mean_all()?)?),
            None => None,
        };
        self.updates += 1;
        Ok(metrics)
    }

    /// Polyak-average the target: `encoder.*` with `encoder_tau`, `q1.*`/`q2.*`
    /// with `critic_tau`. Names must match between critic and target.
    pub fn soft_update_target(&self) -> Result<()> {
        let (t, c) = (&self.target_params, &self.critic_params);
        let tn = t.names();
        let cn = c.names();
        if tn != cn {
            return Err(SacError::ParamMismatch(format!(
                "target critic names {tn:?} differ from critic names {cn:?}"
            )));
        }
        if let Some(n) = tn
            .iter()
            .find(|n| !(n.starts_with("encoder.") || n.starts_with("q1.") || n.starts_with("q2.")))
        {
            return Err(SacError::ParamMismatch(format!(
                "critic parameter `{n}` has no Polyak rate"
            )));
        }
        soft_update_prefix(t, c, self.cfg.encoder_tau, "encoder.")?;
        soft_update_filtered(t, c, self.cfg.critic_tau, |n| {
            n.starts_with("q1.") || n.starts_with("q2.")
        })?;
        Ok(())
    }

    /// Every tensor of the agent's state: parameters of all groups and the
    /// optimizer states, as `<group>/<name>` and `opt.<group>/<name>`.
    pub fn state_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (g, group) in self.groups() {
            for (n, t) in group.to_tensors()? {
                out.insert(format!("{g}/{n}"), t);
            }
        }
        for (g, opt) in [
            ("critic", &self.critic_opt),
            ("actor", &self.actor_opt),
            ("alpha", &self.alpha_opt),
        ] {
            for (n, t) in opt.state_tensors()? {
                out.insert(format!("opt.{g}/{n}"), t);
            }
        }
        Ok(out)
    }

    fn groups(&self) -> [(&'static str, &ParamGroup); 4] {
        [
            ("critic", &self.critic_params),
            ("actor", &self.actor_params),
            ("target", &self.target_params),
            ("alpha", &self.alpha_params),
        ]
    }

    /// Non-tensor state (update count, generators).
    pub fn meta(&self) -> AgentMeta {
        AgentMeta {
            updates: self.updates,
            noise_rng: RngState::of(&self.noise_rng),
            aug_rng: RngState::of(&self.aug_rng),
        }
    }

    /// Restore what [`SacAgent::state_tensors`] and [`SacAgent::meta`] saved
    /// into an agent built with the same configuration.
    pub fn load_state(
        &mut self,
        tensors: &BTreeMap<String, Tensor>,
        meta: &AgentMeta,
    ) -> Result<()> {
        let split = |prefix: &str| -> BTreeMap<String, Tensor> {
            tensors
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
                .collect()
        };
        let known = [
            "critic/",
            "actor/",
            "target/",
            "alpha/",
            "opt.critic/",
            "opt.actor/",
            "opt.alpha/",
        ];
        if let Some(k) = tensors
            .keys()
            .find(|k| !known.iter().any(|p| k.starts_with(p)))
        {
            return Err(SacError::ParamMismatch(format!(
                "unexpected tensor `{k}` in agent state"
            )));
        }
        for (g, group) in self.groups() {
            group.set_from_tensors(&split(&format!("{g}/")))?;
        }
        self.critic_opt.load_state_tensors(&split("opt.critic/"))?;
        self.actor_opt.load_state_tensors(&split("opt.actor/"))?;
        self.alpha_opt.load_state_tensors(&split("opt.alpha/"))?;
        self.updates = meta.updates;
        self.noise_rng = meta.noise_rng.restore();
        self.aug_rng = meta.aug_rng.restore();
        Ok(())
    }

    /// Observation dims the networks see (after augmentation/cropping).
    pub fn network_obs(&self) -> AgentObsSpec {
        self.net_obs
    }

    /// The device the networks live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Mean of `x` over the last dim (helper for metrics).
    #[doc(hidden)]
    pub fn mean_last(x: &Tensor) -> Result<Tensor> {
        Ok(x.mean_keepdim(D::Minus1)?)
    }
}
