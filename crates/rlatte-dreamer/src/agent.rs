//! [`DreamerAgent`]: the world model ([`WorldModel`]: encoder, RSSM, image
//! decoder, reward head), the actor and the value head, their three Adam
//! optimisers, acting ([`DreamerAgent::act`]) and one training step
//! ([`DreamerAgent::train_step`]) as Dreamer v1 takes it: all three losses
//! are computed at the same parameters, then each optimiser steps on its own
//! group with its gradients clipped to a global norm.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Module, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rlatte_nn::{
    clip_grad_norm, Activation, Adam, AdamConfig, Mlp, MlpConfig, ParamGroup, WeightInit,
};

use crate::actor::Actor;
use crate::config::DreamerConfig;
use crate::decoder::ConvDecoder;
use crate::distributions::{diag_normal_kl, free_nats, mean_unit_normal_log_prob, HALF_LOG_2PI};
use crate::encoder::ConvEncoder;
use crate::error::{DreamerError, Result};
use crate::lambda_return::lambda_returns;
use crate::metrics::TrainStepMetrics;
use crate::replay::SequenceBatch;
use crate::rssm::{standard_normal, LatentState, Rssm};

/// Encoder, RSSM, image decoder and reward head, in one parameter group.
#[derive(Debug, Clone)]
pub struct WorldModel {
    /// Image encoder.
    pub encoder: ConvEncoder,
    /// Recurrent state-space model.
    pub rssm: Rssm,
    /// Image decoder.
    pub decoder: ConvDecoder,
    /// Reward head (mean of a unit-variance Gaussian).
    pub reward: Mlp,
}

fn head(cfg: &DreamerConfig, layers: usize, vb: candle_nn::VarBuilder) -> Result<Mlp> {
    Ok(Mlp::new(
        &MlpConfig {
            input_dim: cfg.feature_size(),
            hidden_dims: vec![cfg.units; layers],
            output_dim: 1,
            activation: Activation::Elu,
            init: WeightInit::GlorotUniform,
            kernels: cfg.compute.kernels,
        },
        vb,
    )?)
}

impl WorldModel {
    /// Build (or reuse from `vb`) the world model for `action_dim` actions.
    pub fn new(cfg: &DreamerConfig, action_dim: usize, vb: candle_nn::VarBuilder) -> Result<Self> {
        let encoder = ConvEncoder::new(cfg, vb.pp("encoder"))?;
        let rssm = Rssm::new(cfg, action_dim, encoder.embed_size(), vb.pp("rssm"))?;
        let decoder = ConvDecoder::new(cfg, vb.pp("decoder"))?;
        let reward = head(cfg, cfg.reward_layers, vb.pp("reward"))?;
        Ok(Self {
            encoder,
            rssm,
            decoder,
            reward,
        })
    }
}

/// Frames `u8 [N, 3, H, W]` as the networks see them: `x/255 − ½`, f32.
pub fn preprocess(frames: &[u8], n: usize, size: usize, device: &Device) -> Result<Tensor> {
    if frames.len() != n * 3 * size * size {
        return Err(DreamerError::Input(format!(
            "{} bytes of frames for {n} frames of 3x{size}x{size}",
            frames.len()
        )));
    }
    Ok(Tensor::from_slice(frames, (n, 3, size, size), device)?
        .to_dtype(DType::F32)?
        .affine(1.0 / 255.0, -0.5)?)
}

/// What the agent carries between the steps of one episode: the posterior
/// state and the action last taken.
#[derive(Debug, Clone)]
pub struct ActState {
    latent: LatentState,
    action: Tensor,
}

/// The losses of one step, before any parameter moves.
struct Losses {
    model: Tensor,
    actor: Tensor,
    value: Tensor,
    image_ll: Tensor,
    reward_ll: Tensor,
    kl: Tensor,
    imagined_reward: Tensor,
    actor_std: Tensor,
}

/// A Dreamer agent: world model, actor, value, their optimisers.
pub struct DreamerAgent {
    cfg: DreamerConfig,
    action_dim: usize,
    device: Device,
    model_params: ParamGroup,
    actor_params: ParamGroup,
    value_params: ParamGroup,
    model: WorldModel,
    actor: Actor,
    value: Mlp,
    model_opt: Adam,
    actor_opt: Adam,
    value_opt: Adam,
    train_steps: u64,
}

impl std::fmt::Debug for DreamerAgent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DreamerAgent")
            .field("action_dim", &self.action_dim)
            .field("train_steps", &self.train_steps)
            .field("model_params", &self.model_params.num_params())
            .field("actor_params", &self.actor_params.num_params())
            .field("value_params", &self.value_params.num_params())
            .finish()
    }
}

/// Names of the parameter groups in a checkpoint: `model.`, `actor.`, `value.`.
const GROUPS: [&str; 3] = ["model", "actor", "value"];

impl DreamerAgent {
    /// A fresh agent for `action_dim` actions; every initial value follows
    /// from `seed`.
    pub fn new(cfg: &DreamerConfig, action_dim: usize, seed: u64, device: &Device) -> Result<Self> {
        cfg.validate()?;
        if action_dim == 0 {
            return Err(DreamerError::Input(
                "an agent needs at least one action".into(),
            ));
        }
        let model_params = ParamGroup::new(seed.wrapping_mul(3), device);
        let actor_params = ParamGroup::new(seed.wrapping_mul(3).wrapping_add(1), device);
        let value_params = ParamGroup::new(seed.wrapping_mul(3).wrapping_add(2), device);
        let model = WorldModel::new(cfg, action_dim, model_params.vb())?;
        let actor = Actor::new(cfg, action_dim, actor_params.vb())?;
        let value = head(cfg, cfg.value_layers, value_params.vb().pp("value"))?;
        let adam = |lr: f64| AdamConfig {
            lr,
            eps: cfg.adam_eps,
            ..AdamConfig::default()
        };
        Ok(Self {
            model_opt: Adam::new(&model_params, adam(cfg.model_lr))?,
            actor_opt: Adam::new(&actor_params, adam(cfg.actor_lr))?,
            value_opt: Adam::new(&value_params, adam(cfg.value_lr))?,
            cfg: cfg.clone(),
            action_dim,
            device: device.clone(),
            model_params,
            actor_params,
            value_params,
            model,
            actor,
            value,
            train_steps: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DreamerConfig {
        &self.cfg
    }

    /// Training steps taken so far.
    pub fn train_steps(&self) -> u64 {
        self.train_steps
    }

    /// The world model's parameters.
    pub fn model_params(&self) -> &ParamGroup {
        &self.model_params
    }

    /// The actor's parameters.
    pub fn actor_params(&self) -> &ParamGroup {
        &self.actor_params
    }

    /// The value head's parameters.
    pub fn value_params(&self) -> &ParamGroup {
        &self.value_params
    }

    /// The world model.
    pub fn world_model(&self) -> &WorldModel {
        &self.model
    }

    /// One action in [−1, 1]ᴬ for the frame `frame` (`u8 [3, 64, 64]`).
    /// `state` is `None` at the first step of an episode and is updated in
    /// place. With `explore`, a sample of the policy plus Gaussian noise of
    /// std `expl_noise`, clipped; otherwise the policy's mode.
    pub fn act(
        &self,
        frame: &[u8],
        state: &mut Option<ActState>,
        explore: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f32>> {
        let cfg = &self.cfg;
        let obs = preprocess(frame, 1, cfg.image_size, &self.device)?;
        let embed = self.model.encoder.forward(&obs)?;
        let prev = match state.take() {
            Some(s) => s,
            None => ActState {
                latent: LatentState::zeros(cfg, 1, &self.device)?,
                action: Tensor::zeros((1, self.action_dim), DType::F32, &self.device)?,
            },
        };
        let eps = standard_normal(rng, 1, cfg.stoch_size, &self.device)?;
        let (post, _) = self
            .model
            .rssm
            .obs_step(&prev.latent, &prev.action, &embed, &eps)?;
        let feat = post.features()?;
        let action: Vec<f32> = if explore {
            let eps = standard_normal(rng, 1, self.action_dim, &self.device)?;
            let a: Vec<f32> = self.actor.sample(&feat, &eps)?.flatten_all()?.to_vec1()?;
            let noise = Normal::new(0.0f32, cfg.expl_noise as f32)
                .map_err(|e| DreamerError::Config(format!("`expl_noise`: {e}")))?;
            a.iter()
                .map(|&x| (x + noise.sample(rng)).clamp(-1.0, 1.0))
                .collect()
        } else {
            self.actor.mode(&feat, rng)?
        };
        *state = Some(ActState {
            latent: post,
            action: Tensor::from_slice(&action, (1, self.action_dim), &self.device)?,
        });
        Ok(action)
    }

    /// The losses at the current parameters, for `batch`.
    fn losses(&self, batch: &SequenceBatch, rng: &mut ChaCha8Rng) -> Result<Losses> {
        let cfg = &self.cfg;
        let dev = &self.device;
        let (b, t, a) = (batch.batch, batch.length, self.action_dim);
        if batch.action_dim != a {
            return Err(DreamerError::Input(format!(
                "batch of {}-dimensional actions for an agent with {a}",
                batch.action_dim
            )));
        }
        let n = b * t;
        let obs = preprocess(&batch.frames, n, cfg.image_size, dev)?;
        let embed = self.model.encoder.forward(&obs)?.reshape((b, t, ()))?;
        let actions = Tensor::from_slice(&batch.actions, (b, t, a), dev)?;
        let rewards = Tensor::from_slice(&batch.rewards, n, dev)?;

        // World model: filter the sequence, reconstruct, predict rewards.
        let mut state = LatentState::zeros(cfg, b, dev)?;
        let (mut posts, mut kls) = (Vec::with_capacity(t), Vec::with_capacity(t));
        for step in 0..t {
            let eps = standard_normal(rng, b, cfg.stoch_size, dev)?;
            let (post, prior) = self.model.rssm.obs_step(
                &state,
                &actions.narrow(1, step, 1)?.squeeze(1)?,
                &embed.narrow(1, step, 1)?.squeeze(1)?,
                &eps,
            )?;
            kls.push(diag_normal_kl(
                &post.mean,
                &post.std,
                &prior.mean,
                &prior.std,
            )?);
            posts.push(post.clone());
            state = post;
        }
        let stack = |f: &dyn Fn(&LatentState) -> &Tensor| -> candle_core::Result<Tensor> {
            let parts: Vec<&Tensor> = posts.iter().map(f).collect();
            let s = Tensor::stack(&parts, 1)?; // [B, T, ·]
            s.reshape((n, ()))
        };
        let post_all = LatentState {
            mean: stack(&|s| &s.mean)?,
            std: stack(&|s| &s.std)?,
            stoch: stack(&|s| &s.stoch)?,
            deter: stack(&|s| &s.deter)?,
        };
        let feat = post_all.features()?;
        let image_ll = mean_unit_normal_log_prob(&obs, &self.model.decoder.forward(&feat)?, 3)?;
        let reward_ll =
            mean_unit_normal_log_prob(&rewards, &self.model.reward.forward(&feat)?.squeeze(1)?, 0)?;
        let kl = Tensor::stack(&kls, 0)?.mean_all()?;
        let model = ((free_nats(&kl, cfg.free_nats)? * cfg.kl_scale)? - (&image_ll + &reward_ll)?)?;

        // Behaviour: imagine `horizon` steps from every posterior state. The
        // actor's loss is differentiated through the dynamics and the reward
        // and value heads, but trains only the actor: those three run with
        // detached parameters, so its backward pass computes no gradients for
        // them (the same actor gradient, bit for bit, without the parameter
        // gradients of four networks over 15 × N states).
        let rssm = self.model.rssm.detached();
        let (reward_head, value_head) = (self.model.reward.detached(), self.value.detached());
        let mut imag = post_all.detach();
        let (mut feats, mut stds) = (
            Vec::with_capacity(cfg.horizon),
            Vec::with_capacity(cfg.horizon),
        );
        for _ in 0..cfg.horizon {
            let f = imag.features()?.detach();
            let (mean, std) = self.actor.normal(&f)?;
            let eps = standard_normal(rng, n, a, dev)?;
            let action = (mean + (&std * eps)?)?.tanh()?;
            stds.push(std.mean_all()?);
            let eps = standard_normal(rng, n, cfg.stoch_size, dev)?;
            imag = rssm.img_step(&imag, &action, &eps)?;
            feats.push(imag.features()?);
        }
        let h = cfg.horizon;
        let imag_feat = Tensor::cat(&feats, 0)?; // [H·N, F]
        let reward = reward_head.forward(&imag_feat)?.reshape((h, n))?;
        let value = value_head.forward(&imag_feat)?.reshape((h, n))?;
        let at = |x: &Tensor, i: usize| x.narrow(0, i, 1).and_then(|r| r.squeeze(0));
        let rs = (0..h - 1)
            .map(|i| at(&reward, i))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let vs = (0..h - 1)
            .map(|i| at(&value, i))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let pcont = vec![Tensor::full(cfg.discount as f32, n, dev)?; h - 1];
        let returns = lambda_returns(&rs, &vs, &pcont, &at(&value, h - 1)?, cfg.lambda)?;
        let returns = Tensor::stack(&returns, 0)?; // [H−1, N]
        let weights: Vec<f32> = (0..h - 1)
            .map(|i| cfg.discount.powi(i as i32) as f32)
            .collect();
        let weights = Tensor::from_vec(weights, (h - 1, 1), dev)?;
        let actor = (returns.broadcast_mul(&weights)?.mean_all()? * -1.0)?;
        let value_pred = self
            .value
            .forward(&imag_feat.narrow(0, 0, (h - 1) * n)?.detach())?
            .reshape((h - 1, n))?;
        let target = returns.detach();
        let value_ll = (((target - value_pred)?.sqr()? * -0.5)? - HALF_LOG_2PI)?;
        let value = (value_ll.broadcast_mul(&weights)?.mean_all()? * -1.0)?;
        Ok(Losses {
            model,
            actor,
            value,
            image_ll,
            reward_ll,
            kl,
            imagined_reward: reward.mean_all()?,
            actor_std: Tensor::stack(&stds, 0)?.mean_all()?,
        })
    }

    /// The world-model loss alone for `batch` (no parameter moves): for
    /// evaluation and tests.
    pub fn model_loss(&self, batch: &SequenceBatch, rng: &mut ChaCha8Rng) -> Result<f32> {
        Ok(self.losses(batch, rng)?.model.to_scalar::<f32>()?)
    }

    /// One training step on `batch`: world model, actor and value losses at
    /// the current parameters, then one clipped Adam step per group. A
    /// non-finite loss is an error and moves no parameter.
    pub fn train_step(
        &mut self,
        batch: &SequenceBatch,
        rng: &mut ChaCha8Rng,
    ) -> Result<TrainStepMetrics> {
        let l = self.losses(batch, rng)?;
        let scalar = |t: &Tensor| t.to_dtype(DType::F32).and_then(|t| t.to_scalar::<f32>());
        let (model, actor, value) = (scalar(&l.model)?, scalar(&l.actor)?, scalar(&l.value)?);
        for (q, v) in [
            ("model_loss", model),
            ("actor_loss", actor),
            ("value_loss", value),
        ] {
            if !v.is_finite() {
                return Err(DreamerError::NonFinite {
                    step: self.train_steps,
                    quantity: q,
                    value: v,
                });
            }
        }
        let clip = self.cfg.grad_clip;
        let mut g_model = l.model.backward()?;
        let n_model = clip_grad_norm(&mut g_model, &self.model_params.vars(), clip)?;
        let mut g_actor = l.actor.backward()?;
        let n_actor = clip_grad_norm(&mut g_actor, &self.actor_params.vars(), clip)?;
        let mut g_value = l.value.backward()?;
        let n_value = clip_grad_norm(&mut g_value, &self.value_params.vars(), clip)?;
        // Each optimiser holds only its own group's parameters, so the actor's
        // gradients through the dynamics never move the world model.
        self.model_opt.step(&g_model)?;
        self.actor_opt.step(&g_actor)?;
        self.value_opt.step(&g_value)?;
        let metrics = TrainStepMetrics {
            train_step: self.train_steps,
            model_loss: model,
            image_log_lik: scalar(&l.image_ll)?,
            reward_log_lik: scalar(&l.reward_ll)?,
            kl: scalar(&l.kl)?,
            actor_loss: actor,
            value_loss: value,
            imagined_reward: scalar(&l.imagined_reward)?,
            actor_std: scalar(&l.actor_std)?,
            grad_norms: [n_model as f32, n_actor as f32, n_value as f32],
        };
        self.train_steps += 1;
        Ok(metrics)
    }

    /// Every parameter and optimiser state, named `<group>.<param>` and
    /// `<group>.adam.<param>.{m,v,step}`, plus `train_steps`.
    pub fn state_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        let parts = [
            (&self.model_params, &self.model_opt),
            (&self.actor_params, &self.actor_opt),
            (&self.value_params, &self.value_opt),
        ];
        for (name, (params, opt)) in GROUPS.iter().zip(parts) {
            for (k, v) in params.to_tensors()? {
                out.insert(format!("{name}.{k}"), v);
            }
            for (k, v) in opt.state_tensors()? {
                out.insert(format!("{name}.adam.{k}"), v);
            }
        }
        out.insert(
            "train_steps".into(),
            Tensor::new(self.train_steps as i64, &self.device)?,
        );
        Ok(out)
    }

    /// Restore what [`Self::state_tensors`] saved; every name must match.
    pub fn load_state_tensors(&mut self, state: &BTreeMap<String, Tensor>) -> Result<()> {
        let parts: [(&ParamGroup, &mut Adam); 3] = [
            (&self.model_params, &mut self.model_opt),
            (&self.actor_params, &mut self.actor_opt),
            (&self.value_params, &mut self.value_opt),
        ];
        let mut used = 1usize;
        for (name, (params, opt)) in GROUPS.iter().zip(parts) {
            let prefix = format!("{name}.");
            let adam_prefix = format!("{name}.adam.");
            let mut p = BTreeMap::new();
            let mut o = BTreeMap::new();
            for (k, v) in state {
                if let Some(rest) = k.strip_prefix(&adam_prefix) {
                    o.insert(rest.to_string(), v.clone());
                } else if let Some(rest) = k.strip_prefix(&prefix) {
                    p.insert(rest.to_string(), v.clone());
                }
            }
            used += p.len() + o.len();
            params.set_from_tensors(&p)?;
            opt.load_state_tensors(&o)?;
        }
        let steps = state
            .get("train_steps")
            .ok_or_else(|| DreamerError::Input("agent state has no `train_steps`".into()))?;
        if used != state.len() {
            return Err(DreamerError::Input(format!(
                "agent state holds {} tensors, {used} of them known",
                state.len()
            )));
        }
        let steps = steps.to_dtype(DType::I64)?.to_scalar::<i64>()?;
        self.train_steps = u64::try_from(steps)
            .map_err(|_| DreamerError::Input(format!("negative `train_steps` {steps}")))?;
        Ok(())
    }

    /// Uniformly random actions in [−1, 1]ᴬ (the prefill policy).
    pub fn random_action(&self, rng: &mut ChaCha8Rng) -> Vec<f32> {
        (0..self.action_dim)
            .map(|_| rng.gen_range(-1.0f32..=1.0))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_actor_loss_differentiates_only_the_actor() {
        let dev = Device::Cpu;
        let cfg = DreamerConfig {
            cnn_depth: 4,
            deter_size: 16,
            stoch_size: 4,
            hidden_size: 16,
            units: 16,
            horizon: 4,
            ..DreamerConfig::default()
        };
        let agent = DreamerAgent::new(&cfg, 2, 1, &dev).unwrap();
        let (b, t) = (2, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let batch = SequenceBatch {
            batch: b,
            length: t,
            action_dim: 2,
            frames: (0..b * t * 3 * 64 * 64).map(|_| rng.gen()).collect(),
            actions: (0..b * t * 2).map(|_| rng.gen_range(-1.0..1.0)).collect(),
            rewards: (0..b * t).map(|_| rng.gen()).collect(),
        };
        let l = agent.losses(&batch, &mut rng).unwrap();
        let g = l.actor.backward().unwrap();
        // Every actor parameter gets a non-zero gradient, through the
        // dynamics and the reward and value heads; no world-model or value
        // parameter gets one at all (they were detached, so none was computed).
        for v in agent.actor_params().vars() {
            let gv = g.get(v.as_tensor()).expect("actor gradient");
            let norm = gv
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0);
        }
        let mut others = agent.model_params().vars();
        others.extend(agent.value_params().vars());
        assert!(others.len() > 20);
        for v in &others {
            assert!(g.get(v.as_tensor()).is_none());
        }
        // The model's own loss still trains the model, and only the model.
        let gm = l.model.backward().unwrap();
        assert!(agent
            .model_params()
            .vars()
            .iter()
            .all(|v| gm.get(v.as_tensor()).is_some()));
        assert!(agent
            .actor_params()
            .vars()
            .iter()
            .all(|v| gm.get(v.as_tensor()).is_none()));
    }
}
