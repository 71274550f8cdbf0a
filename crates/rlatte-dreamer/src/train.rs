//! [`DreamerTrainer`]: Dreamer's loop over a `dyn Env` (already wrapped with
//! the action repeat and rendering 64×64 frames): `prefill_env_steps` of
//! uniformly random actions, then, every `train_every_env_steps`,
//! `train_steps` training steps on sequences from the replay, acting with
//! the policy plus exploration noise in between; deterministic evaluations
//! on a second env; checkpoints at episode ends.
//!
//! Step counts are [`StepCounter`]s; metrics go to a [`DreamerObserver`];
//! checkpoints to a [`DreamerCheckpointSink`]. Every random stream (networks,
//! replay sampling and training noise, acting, environment seeds) is seeded
//! from the run's seed and saved in checkpoints, so a resumed run continues
//! exactly as an uninterrupted one, provided it is resumed from an
//! episode-end checkpoint. A stop request is honoured before the next
//! training step or env step, whichever comes first, so a round of training
//! steps (minutes on a CPU) is not waited for: the checkpoint records the
//! round's steps still to do and the resumed run does them first. If the
//! episode in progress has taken no env step yet (a round at an episode's
//! start, where Dreamer's rounds fall on DMC tasks), it is un-started and
//! the resume is exact too; otherwise the unfinished episode is dropped
//! (only finished episodes enter the replay) and the resume starts a fresh
//! one.

use std::time::Instant;

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_envs::{run_episode, Env, EnvSpec, EpisodeSummary, Observation, Observe, PolicyObs};
use rlatte_sac::{Budget, EpisodeMetrics, EvalMetrics, RngState, StepCounter, StopFlag};
use serde::{Deserialize, Serialize};

use crate::agent::{ActState, DreamerAgent};
use crate::checkpoint::{DreamerCheckpoint, LoadedDreamerCheckpoint};
use crate::config::{DreamerConfig, DreamerTrainConfig};
use crate::error::{DreamerError, Result};
use crate::metrics::TrainStepMetrics;
use crate::replay::{Episode, EpisodeReplay};

/// Receives the metrics of a run (the caller logs them).
pub trait DreamerObserver {
    /// A training episode finished.
    fn on_episode(&mut self, _metrics: &EpisodeMetrics) {}
    /// A training step finished; `at` is the loop's count when it ran.
    fn on_train_step(&mut self, _metrics: &TrainStepMetrics, _at: &StepCounter) {}
    /// An evaluation finished.
    fn on_eval(&mut self, _metrics: &EvalMetrics) {}
}

/// An observer that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoopDreamerObserver;

impl DreamerObserver for NoopDreamerObserver {}

/// Why a checkpoint was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DreamerCheckpointKind {
    /// Periodic, at an episode end.
    Periodic,
    /// The end of the run.
    Final,
    /// A stop was requested (the unfinished episode, if any, is dropped).
    Interrupted,
}

/// Persists checkpoints the loop hands over (the CLI writes run folders).
pub trait DreamerCheckpointSink {
    /// Persist `ckpt`.
    fn save(&mut self, ckpt: &DreamerCheckpoint<'_>, kind: DreamerCheckpointKind) -> Result<()>;
}

/// A sink that keeps nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoopDreamerSink;

impl DreamerCheckpointSink for NoopDreamerSink {
    fn save(&mut self, _: &DreamerCheckpoint<'_>, _: DreamerCheckpointKind) -> Result<()> {
        Ok(())
    }
}

/// Loop state that is not the agent or the replay (saved in checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DreamerTrainerState {
    /// Agent and env steps.
    pub counter: StepCounter,
    /// Training episodes started.
    pub episodes: u64,
    /// Evaluations done.
    pub evals: u64,
    /// Env step of the next evaluation.
    pub next_eval_at: u64,
    /// Env step of the last training round (`None` before the first).
    pub last_train_at: Option<u64>,
    /// Training steps of the current round still to do: 0 between rounds,
    /// more in a checkpoint taken by a stop request mid-round (the resumed
    /// run does them before anything else). Absent in checkpoints from
    /// before this field existed, which were all taken between rounds.
    #[serde(default)]
    pub round_steps_left: u64,
    /// Env step after which the next periodic checkpoint is due.
    pub next_checkpoint_at: u64,
    /// Replay sampling and training noise.
    pub train_rng: RngState,
    /// Acting (policy samples, exploration noise, prefill actions).
    pub act_rng: RngState,
    /// Evaluation (latent samples, mode samples).
    pub eval_rng: RngState,
}

/// What a finished run returns.
#[derive(Debug, Clone, PartialEq)]
pub struct DreamerSummary {
    /// Agent steps done.
    pub agent_steps: u64,
    /// Env steps done.
    pub env_steps: u64,
    /// The last evaluation.
    pub last_eval: Option<EvalMetrics>,
    /// The run stopped early on its [`StopFlag`].
    pub interrupted: bool,
}

pub(crate) use rlatte_sac::mix_seed as mix;

/// Dreamer's training loop.
pub struct DreamerTrainer {
    cfg: DreamerConfig,
    train: DreamerTrainConfig,
    spec: EnvSpec,
    agent: DreamerAgent,
    replay: EpisodeReplay,
    state: DreamerTrainerState,
    train_rng: ChaCha8Rng,
    act_rng: ChaCha8Rng,
    eval_rng: ChaCha8Rng,
    stop: Option<StopFlag>,
}

impl std::fmt::Debug for DreamerTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DreamerTrainer")
            .field("spec", &self.spec.name)
            .field("state", &self.state)
            .finish()
    }
}

fn frame_len_of(spec: &EnvSpec, cfg: &DreamerConfig) -> Result<usize> {
    match spec.pixels {
        Some(p) if p.channels == 3 && p.height == cfg.image_size && p.width == cfg.image_size => {
            Ok(p.len())
        }
        other => Err(DreamerError::Config(format!(
            "Dreamer needs an env rendering 3x{s}x{s} frames (no frame stack); `{}` renders {other:?}",
            spec.name,
            s = cfg.image_size
        ))),
    }
}

impl DreamerTrainer {
    /// A fresh run on envs with spec `spec`.
    pub fn new(
        cfg: &DreamerConfig,
        train: &DreamerTrainConfig,
        spec: &EnvSpec,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        train.validate()?;
        let frame_len = frame_len_of(spec, cfg)?;
        let agent = DreamerAgent::new(cfg, spec.action_dim(), mix(train.seed, 0, 0), device)?;
        let replay = EpisodeReplay::new(frame_len, spec.action_dim())?;
        let rng = |tag| ChaCha8Rng::seed_from_u64(mix(train.seed, tag, 0));
        let (train_rng, act_rng, eval_rng) = (rng(1), rng(2), rng(5));
        let state = DreamerTrainerState {
            counter: StepCounter::new(train.action_repeat),
            episodes: 0,
            evals: 0,
            next_eval_at: 0,
            last_train_at: None,
            round_steps_left: 0,
            next_checkpoint_at: train.checkpoint_every_env_steps,
            train_rng: RngState::of(&train_rng),
            act_rng: RngState::of(&act_rng),
            eval_rng: RngState::of(&eval_rng),
        };
        Ok(Self {
            cfg: cfg.clone(),
            train: train.clone(),
            spec: spec.clone(),
            agent,
            replay,
            state,
            train_rng,
            act_rng,
            eval_rng,
            stop: None,
        })
    }

    /// Continue a run from a checkpoint (its replay is required).
    pub fn resume(ckpt: LoadedDreamerCheckpoint, device: &Device) -> Result<Self> {
        let LoadedDreamerCheckpoint {
            meta,
            agent_state,
            replay,
        } = ckpt;
        let mut t = Self::new(&meta.dreamer, &meta.train, &meta.spec, device)?;
        t.agent.load_state_tensors(&agent_state)?;
        t.replay = replay.ok_or_else(|| {
            DreamerError::Config(
                "the checkpoint holds no replay (checkpoint_replay was off): it cannot resume"
                    .into(),
            )
        })?;
        if t.replay.frame_len() != frame_len_of(&meta.spec, &meta.dreamer)?
            || t.replay.action_dim() != meta.spec.action_dim()
        {
            return Err(DreamerError::Input(
                "the checkpoint's replay does not match its env".into(),
            ));
        }
        t.train_rng = meta.state.train_rng.restore();
        t.act_rng = meta.state.act_rng.restore();
        t.eval_rng = meta.state.eval_rng.restore();
        t.state = meta.state;
        Ok(t)
    }

    /// Stop cleanly (with an interrupted checkpoint) once `flag` is raised.
    pub fn set_stop_flag(&mut self, flag: StopFlag) {
        self.stop = Some(flag);
    }

    /// Change the env-step budget (to extend a finished run).
    pub fn set_env_steps(&mut self, env_steps: u64) {
        self.train.env_steps = env_steps;
    }

    /// The agent.
    pub fn agent(&self) -> &DreamerAgent {
        &self.agent
    }

    /// The replay.
    pub fn replay(&self) -> &EpisodeReplay {
        &self.replay
    }

    /// The loop state.
    pub fn state(&self) -> &DreamerTrainerState {
        &self.state
    }

    /// The configurations.
    pub fn configs(&self) -> (&DreamerConfig, &DreamerTrainConfig) {
        (&self.cfg, &self.train)
    }

    fn checkpoint(&mut self) -> DreamerCheckpoint<'_> {
        self.state.train_rng = RngState::of(&self.train_rng);
        self.state.act_rng = RngState::of(&self.act_rng);
        self.state.eval_rng = RngState::of(&self.eval_rng);
        DreamerCheckpoint {
            dreamer: &self.cfg,
            train: &self.train,
            spec: &self.spec,
            agent: &self.agent,
            state: &self.state,
            replay: self.train.checkpoint_replay.then_some(&self.replay),
        }
    }

    fn frame<'o>(&self, obs: &'o Observation) -> Result<&'o [u8]> {
        let len = self.replay.frame_len();
        match &obs.pixels {
            Some(p) if p.len() == len => Ok(p),
            _ => Err(DreamerError::Input(format!(
                "env `{}` returned no {len}-byte frame (is rendering on?)",
                self.spec.name
            ))),
        }
    }

    /// Evaluate the policy's mode for `eval_episodes` episodes on `env`
    /// ([`eval_episode`] each, from seeds of the run's seed and the count of
    /// evaluations so far).
    pub fn evaluate(&mut self, env: &mut dyn Env) -> Result<EvalMetrics> {
        let mut returns = Vec::with_capacity(self.train.eval_episodes);
        for ep in 0..self.train.eval_episodes {
            let seed = mix(self.train.seed, 3, self.state.evals * 1_000_003 + ep as u64);
            let episode = eval_episode(&self.agent, env, seed, &mut self.eval_rng, |_| Ok(()))?;
            returns.push(episode.episode_return);
        }
        self.state.evals += 1;
        let mean_return = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
        Ok(EvalMetrics {
            agent_steps: self.state.counter.agent_steps(),
            env_steps: self.state.counter.env_steps(),
            returns,
            mean_return,
        })
    }

    /// Whether a training round is due at the current env step (Dreamer's
    /// "every": the first call after the prefill, then each `every` env steps).
    /// The first round also waits until the replay holds an episode of at
    /// least `batch_length` observations, so a prefill shorter than one
    /// episode (or ending mid-episode) delays training instead of failing;
    /// the schedule then counts from that first round.
    fn train_due(&mut self) -> bool {
        let now = self.state.counter.env_steps();
        if now < self.train.prefill_env_steps {
            return false;
        }
        match self.state.last_train_at {
            None if !self.replay.can_sample(self.train.batch_length) => false,
            None => {
                self.state.last_train_at = Some(now);
                true
            }
            Some(last) if now >= last + self.train.train_every_env_steps => {
                self.state.last_train_at = Some(last + self.train.train_every_env_steps);
                true
            }
            Some(_) => false,
        }
    }

    /// Run until the env-step budget is used: collect and train on `env`,
    /// evaluate on `eval_env`, report to `observer`, checkpoint through `sink`.
    pub fn run(
        &mut self,
        env: &mut dyn Env,
        eval_env: &mut dyn Env,
        observer: &mut dyn DreamerObserver,
        sink: &mut dyn DreamerCheckpointSink,
    ) -> Result<DreamerSummary> {
        let budget = Budget {
            env_steps: self.train.env_steps,
        };
        let mut last_eval = None;
        env.set_render(true);
        'episodes: loop {
            self.evaluate_if_due(eval_env, observer, &mut last_eval)?;
            if budget.exhausted(&self.state.counter) {
                break;
            }
            let mut ts = env.reset(mix(self.train.seed, 4, self.state.episodes))?;
            self.state.episodes += 1;
            let a_dim = self.spec.action_dim();
            let mut ep = Episode {
                frames: self.frame(&ts.observation)?.to_vec(),
                actions: vec![0.0; a_dim],
                rewards: vec![0.0],
            };
            let mut act_state: Option<ActState> = None;
            let (mut ret, mut steps, start) = (0.0f64, 0u64, Instant::now());
            loop {
                if self.state.round_steps_left == 0 && self.train_due() {
                    self.state.round_steps_left = self.train.train_steps;
                }
                // the stop flag is looked at before every training step and
                // before acting
                loop {
                    if self.stop.as_ref().is_some_and(StopFlag::is_raised) {
                        if steps == 0 {
                            // nothing of this episode happened: the resumed
                            // run starts it again from the same seed
                            self.state.episodes -= 1;
                        }
                        let ck = self.checkpoint();
                        sink.save(&ck, DreamerCheckpointKind::Interrupted)?;
                        return Ok(DreamerSummary {
                            agent_steps: self.state.counter.agent_steps(),
                            env_steps: self.state.counter.env_steps(),
                            last_eval,
                            interrupted: true,
                        });
                    }
                    if self.state.round_steps_left == 0 {
                        break;
                    }
                    let batch = self.replay.sample(
                        self.train.batch_size,
                        self.train.batch_length,
                        &mut self.train_rng,
                    )?;
                    let m = self.agent.train_step(&batch, &mut self.train_rng)?;
                    self.state.round_steps_left -= 1;
                    observer.on_train_step(&m, &self.state.counter);
                }
                let frame = self.frame(&ts.observation)?;
                let action = if self.state.counter.env_steps() < self.train.prefill_env_steps {
                    self.agent.random_action(&mut self.act_rng)
                } else {
                    self.agent
                        .act(frame, &mut act_state, true, &mut self.act_rng)?
                };
                ts = env.step(&self.spec.action_from_unit(&action))?;
                self.state.counter.advance();
                steps += 1;
                ret += ts.reward;
                ep.frames.extend_from_slice(self.frame(&ts.observation)?);
                ep.actions.extend_from_slice(&action);
                ep.rewards.push(ts.reward as f32);
                if ts.is_last() {
                    break;
                }
                self.spec.check_episode_length(steps as usize)?;
                if budget.exhausted(&self.state.counter) {
                    // The budget ends mid-episode: the episode is not stored.
                    break 'episodes;
                }
            }
            self.replay.add(ep)?;
            observer.on_episode(&EpisodeMetrics {
                episode: self.state.episodes - 1,
                episode_return: ret,
                agent_steps: steps,
                total_agent_steps: self.state.counter.agent_steps(),
                total_env_steps: self.state.counter.env_steps(),
                terminated: ts.terminated,
                agent_steps_per_sec: steps as f64 / start.elapsed().as_secs_f64().max(1e-9),
            });
            let now = self.state.counter.env_steps();
            if self.train.checkpoint_every_env_steps > 0
                && now >= self.state.next_checkpoint_at
                && !budget.exhausted(&self.state.counter)
            {
                while self.state.next_checkpoint_at <= now {
                    self.state.next_checkpoint_at += self.train.checkpoint_every_env_steps;
                }
                let ck = self.checkpoint();
                sink.save(&ck, DreamerCheckpointKind::Periodic)?;
            }
        }
        self.evaluate_if_due(eval_env, observer, &mut last_eval)?;
        let ck = self.checkpoint();
        sink.save(&ck, DreamerCheckpointKind::Final)?;
        Ok(DreamerSummary {
            agent_steps: self.state.counter.agent_steps(),
            env_steps: self.state.counter.env_steps(),
            last_eval,
            interrupted: false,
        })
    }

    /// Evaluate when the env step has reached the next evaluation point.
    fn evaluate_if_due(
        &mut self,
        eval_env: &mut dyn Env,
        observer: &mut dyn DreamerObserver,
        last: &mut Option<EvalMetrics>,
    ) -> Result<bool> {
        let every = self.train.eval_every_env_steps;
        let now = self.state.counter.env_steps();
        if every == 0 || now < self.state.next_eval_at {
            return Ok(false);
        }
        let m = self.evaluate(eval_env)?;
        observer.on_eval(&m);
        *last = Some(m);
        while self.state.next_eval_at <= now {
            self.state.next_eval_at += every;
        }
        Ok(true)
    }
}

/// One episode of `agent`'s deterministic policy (the mode of its action
/// distribution; the posterior still samples its stochastic state from
/// `rng`) on `env` from `seed`, through rlatte-envs' episode runner, one
/// frame per observation: what [`DreamerTrainer::evaluate`] runs for each of
/// its episodes. `each` sees every frame the agent acts on (`u8 [3, H, W]`),
/// before its action, e.g. to record a video. Returns the episode's summary.
pub fn eval_episode(
    agent: &DreamerAgent,
    env: &mut dyn Env,
    seed: u64,
    rng: &mut ChaCha8Rng,
    mut each: impl FnMut(&[u8]) -> Result<()>,
) -> Result<EpisodeSummary> {
    let observe = Observe::Pixels {
        frames: 1,
        resize: None,
    };
    let mut act_state: Option<ActState> = None;
    run_episode(env, seed, observe, |obs| match obs {
        PolicyObs::Pixels(frame) => {
            each(frame)?;
            agent.act(frame, &mut act_state, false, rng)
        }
        PolicyObs::State(_) => Err(DreamerError::Input(
            "Dreamer acts on pixels, the runner showed it the state".into(),
        )),
    })
}
