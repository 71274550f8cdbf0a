//! The training loop: [`Trainer`] runs SAC on any `dyn Env` (action repeat
//! inside the env stack), with uniform random actions for the first
//! `init_steps` agent steps, `updates_per_step` updates (1 by default) per
//! agent step after that, periodic deterministic evaluation on a separate
//! env, and checkpoints through the
//! caller's [`CheckpointSink`]. It never logs or writes files itself: metrics go
//! to a [`TrainObserver`].
//!
//! The env must return ONE frame per observation (no FrameStack wrapper): the
//! loop stacks frames for acting and the replay stores each frame once.
//! Periodic checkpoints are taken at the first episode end after every
//! `checkpoint_every_agent_steps`, so a resumed run (with the replay in the
//! checkpoint and seeded, deterministic envs) continues exactly.
//!
//! A [`StopFlag`] handed to [`Trainer::set_stop_flag`] (the CLI sets it from
//! SIGTERM/SIGINT; the library installs no handlers) stops the loop at the next
//! agent-step boundary, after the update in progress: it writes an
//! [`CheckpointKind::Interrupted`] checkpoint (mid-episode if need be) and
//! returns with [`TrainSummary::interrupted`] set, and a resume from that
//! checkpoint logs no row twice.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_encoder::FRAME_CHANNELS;
use rlatte_envs::{
    run_episode, Env, EnvSpec, FrameStacker, Observation, Observe, PixelShape, PolicyObs,
};
use serde::{Deserialize, Serialize};

use crate::agent::{AgentObsSpec, ObsRef, SacAgent};
use crate::checkpoint::{Checkpoint, CheckpointKind, FailureReport, LoadedCheckpoint};
use crate::config::{ObservationConfig, SacConfig, TrainConfig};
use crate::error::{Result, SacError};
use crate::metrics::{EpisodeMetrics, EvalMetrics, UpdateMetrics};
use crate::replay::{ReplayBuffer, ReplayLayout, SampleBuffers};
use crate::rng::RngState;

/// Counts agent steps and converts them to env steps (× action repeat).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepCounter {
    agent_steps: u64,
    action_repeat: u64,
}

impl StepCounter {
    /// A counter at zero.
    pub fn new(action_repeat: u64) -> Self {
        Self {
            agent_steps: 0,
            action_repeat,
        }
    }

    /// Agent steps (policy decisions) so far.
    pub fn agent_steps(&self) -> u64 {
        self.agent_steps
    }

    /// Env steps (physics control steps) so far.
    pub fn env_steps(&self) -> u64 {
        self.agent_steps * self.action_repeat
    }

    /// The action repeat.
    pub fn action_repeat(&self) -> u64 {
        self.action_repeat
    }

    /// Count one agent step.
    pub fn advance(&mut self) {
        self.agent_steps += 1;
    }
}

/// A budget in env steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Budget {
    /// Env steps allowed.
    pub env_steps: u64,
}

impl Budget {
    /// True when `counter` has used the whole budget.
    pub fn exhausted(&self, counter: &StepCounter) -> bool {
        counter.env_steps() >= self.env_steps
    }

    /// Agent steps the budget allows at `action_repeat` (rounded up).
    pub fn agent_steps(&self, action_repeat: u64) -> u64 {
        self.env_steps.div_ceil(action_repeat.max(1))
    }
}

/// Receives the metrics of a run (the caller logs them).
pub trait TrainObserver {
    /// A training episode finished.
    fn on_episode(&mut self, _metrics: &EpisodeMetrics) {}
    /// An update finished; `at` is the loop's step count when it ran (the
    /// agent steps done before it: the update that precedes acting at agent
    /// step `at.agent_steps()`).
    fn on_update(&mut self, _metrics: &UpdateMetrics, _at: &StepCounter) {}
    /// An evaluation finished.
    fn on_eval(&mut self, _metrics: &EvalMetrics) {}
}

/// An observer that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoopObserver;

impl TrainObserver for NoopObserver {}

/// Persists checkpoints the loop hands over (the CLI writes run folders).
pub trait CheckpointSink {
    /// Persist `ckpt`; `kind` says why it was taken.
    fn save(&mut self, ckpt: &Checkpoint<'_>, kind: &CheckpointKind) -> Result<()>;
}

/// Loop state that is not the agent or the replay (saved in checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// Agent and env steps.
    pub counter: StepCounter,
    /// Training episodes started.
    pub episodes: u64,
    /// Evaluations done.
    pub evals: u64,
    /// Agent step of the next evaluation.
    pub next_eval_at: u64,
    /// Agent step after which the next periodic checkpoint is due.
    pub next_checkpoint_at: Option<u64>,
    /// Replay-sampling generator.
    pub sample_rng: RngState,
    /// Generator of the initial uniform random actions.
    pub explore_rng: RngState,
    /// Whether the state was saved mid-episode (a resume then starts a new episode).
    pub mid_episode: bool,
}

/// What a finished run returns.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSummary {
    /// Agent steps done.
    pub agent_steps: u64,
    /// Env steps done.
    pub env_steps: u64,
    /// Training episodes started.
    pub episodes: u64,
    /// The last evaluation.
    pub last_eval: Option<EvalMetrics>,
    /// The run stopped early on its [`StopFlag`] (an interrupted checkpoint was
    /// written; the budget is not used up).
    pub interrupted: bool,
}

/// A request to stop a [`Trainer`] cleanly, shareable with a signal handler or
/// another thread.
#[derive(Debug, Clone, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    /// A flag that is not raised.
    pub fn new() -> Self {
        Self::default()
    }

    /// Ask the trainer to stop at the next agent-step boundary.
    pub fn raise(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn is_raised(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The shared atomic (e.g. for `signal_hook::flag::register`).
    pub fn as_atomic(&self) -> &Arc<AtomicBool> {
        &self.0
    }
}

use crate::rng::mix_seed as mix;

/// Runs SAC on an environment.
#[derive(Debug)]
pub struct Trainer {
    sac: SacConfig,
    train: TrainConfig,
    spec: EnvSpec,
    agent: SacAgent,
    replay: ReplayBuffer,
    state: TrainerState,
    sample_rng: ChaCha8Rng,
    explore_rng: ChaCha8Rng,
    samples: SampleBuffers,
    frame: Option<PixelShape>,
    stop: Option<StopFlag>,
}

fn check_spec(
    sac: &SacConfig,
    spec: &EnvSpec,
) -> Result<(AgentObsSpec, ReplayLayout, Option<PixelShape>)> {
    if spec.action_dim() == 0 || spec.action_high.len() != spec.action_dim() {
        return Err(SacError::Config(format!(
            "env `{}` has a malformed action spec",
            spec.name
        )));
    }
    for (lo, hi) in spec.action_low.iter().zip(&spec.action_high) {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(SacError::Config(format!(
                "env `{}` has action bounds [{lo}, {hi}]; SAC needs finite bounds low < high",
                spec.name
            )));
        }
    }
    Ok(match &sac.observation {
        ObservationConfig::Pixels(_) => {
            let f = spec.pixels.ok_or_else(|| {
                SacError::Config(format!(
                    "env `{}` renders no pixels but the agent observes pixels",
                    spec.name
                ))
            })?;
            if f.channels != FRAME_CHANNELS {
                return Err(SacError::Config(format!(
                    "env `{}` returns {} channels; the trainer stacks frames itself and needs single RGB frames (no FrameStack wrapper)",
                    spec.name, f.channels
                )));
            }
            let layout = ReplayLayout {
                frame: Some(f),
                state_dim: 0,
                action_dim: spec.action_dim(),
            };
            (AgentObsSpec::Pixels(f), layout, Some(f))
        }
        ObservationConfig::State => {
            if spec.state_dim == 0 {
                return Err(SacError::Config(format!(
                    "env `{}` has an empty state",
                    spec.name
                )));
            }
            let layout = ReplayLayout {
                frame: None,
                state_dim: spec.state_dim,
                action_dim: spec.action_dim(),
            };
            (AgentObsSpec::State(spec.state_dim), layout, None)
        }
    })
}

impl Trainer {
    /// A fresh run for an env with `spec`.
    pub fn new(
        sac: &SacConfig,
        train: &TrainConfig,
        spec: &EnvSpec,
        device: &Device,
    ) -> Result<Self> {
        train.validate()?;
        let (obs_spec, layout, frame) = check_spec(sac, spec)?;
        let obs_spec = match (obs_spec, frame) {
            (AgentObsSpec::Pixels(f), _) => AgentObsSpec::Pixels(PixelShape {
                channels: f.channels * train.replay.frame_stack,
                ..f
            }),
            (s, _) => s,
        };
        let agent = SacAgent::new(sac, obs_spec, spec.action_dim(), train.seed, device)?;
        let replay = ReplayBuffer::new(&train.replay, layout)?;
        let sample_rng = ChaCha8Rng::seed_from_u64(mix(train.seed, 1, 0));
        let explore_rng = ChaCha8Rng::seed_from_u64(mix(train.seed, 2, 0));
        let state = TrainerState {
            counter: StepCounter::new(train.action_repeat),
            episodes: 0,
            evals: 0,
            next_eval_at: 0,
            next_checkpoint_at: train.checkpoint_every_agent_steps,
            sample_rng: RngState::of(&sample_rng),
            explore_rng: RngState::of(&explore_rng),
            mid_episode: false,
        };
        Ok(Self {
            sac: sac.clone(),
            train: train.clone(),
            spec: spec.clone(),
            agent,
            replay,
            state,
            sample_rng,
            explore_rng,
            samples: SampleBuffers::default(),
            frame,
            stop: None,
        })
    }

    /// Stop cleanly when `flag` is raised (see the module docs).
    pub fn set_stop_flag(&mut self, flag: StopFlag) {
        self.stop = Some(flag);
    }

    /// Continue the run saved in `ckpt` (built for an env with `spec`). Without
    /// a replay in the checkpoint the replay restarts empty (not exact). The
    /// networks compute as `ckpt.meta.sac.compute` says: set it first to
    /// continue with another precision or kernels (checkpoints written before
    /// the field existed say fp32).
    pub fn resume(ckpt: LoadedCheckpoint, spec: &EnvSpec, device: &Device) -> Result<Self> {
        let mut t = Self::new(&ckpt.meta.sac, &ckpt.meta.train, spec, device)?;
        t.agent
            .load_state(&ckpt.tensors, &ckpt.meta.agent)
            .map_err(|e| SacError::BadFile {
                path: ckpt.dir.join(crate::checkpoint_files::AGENT_FILE),
                reason: format!("does not hold the agent its state.ron describes: {e}"),
            })?;
        if let Some(r) = ckpt.replay {
            if r.layout() != t.replay.layout()
                || r.config().frame_stack != t.train.replay.frame_stack
            {
                return Err(SacError::BadFile {
                    path: ckpt.dir.join(crate::checkpoint_files::REPLAY_FILE),
                    reason: format!(
                        "holds {:?} with frame_stack {}; the checkpoint's agent and env need {:?} with frame_stack {} (the checkpoint replay layout does not match the env)",
                        r.layout(),
                        r.config().frame_stack,
                        t.replay.layout(),
                        t.train.replay.frame_stack
                    ),
                });
            }
            t.replay = r;
        }
        t.sample_rng = ckpt.meta.trainer.sample_rng.restore();
        t.explore_rng = ckpt.meta.trainer.explore_rng.restore();
        t.state = ckpt.meta.trainer;
        Ok(t)
    }

    /// Change the budget (e.g. to extend a resumed run).
    pub fn set_total_env_steps(&mut self, env_steps: u64) {
        self.train.total_env_steps = env_steps;
    }

    /// The agent.
    pub fn agent(&self) -> &SacAgent {
        &self.agent
    }

    /// The agent, mutably.
    pub fn agent_mut(&mut self) -> &mut SacAgent {
        &mut self.agent
    }

    /// The replay buffer.
    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    /// The loop state.
    pub fn state(&self) -> &TrainerState {
        &self.state
    }

    /// The run's configurations.
    pub fn configs(&self) -> (&SacConfig, &TrainConfig) {
        (&self.sac, &self.train)
    }

    fn checkpoint(&mut self) -> Checkpoint<'_> {
        self.state.sample_rng = RngState::of(&self.sample_rng);
        self.state.explore_rng = RngState::of(&self.explore_rng);
        Checkpoint {
            sac: &self.sac,
            train: &self.train,
            spec: &self.spec,
            agent: &self.agent,
            state: &self.state,
            replay: self.train.checkpoint_replay.then_some(&self.replay),
        }
    }

    fn to_env_action(&self, a: &[f32]) -> Vec<f32> {
        self.spec.action_from_unit(a)
    }

    fn frame_of<'o>(&self, obs: &'o Observation) -> Result<Option<&'o [u8]>> {
        match self.frame {
            None => Ok(None),
            Some(f) => match &obs.pixels {
                Some(p) if p.len() == f.len() => Ok(Some(p)),
                _ => Err(SacError::Input(format!(
                    "env observation pixels do not match the spec's {}x{}x{} frame",
                    f.channels, f.height, f.width
                ))),
            },
        }
    }

    fn stacker(&self) -> Result<Option<FrameStacker>> {
        Ok(match self.frame {
            Some(f) => Some(FrameStacker::new(self.train.replay.frame_stack, f.len())?),
            None => None,
        })
    }

    /// Evaluate the deterministic policy for `eval_episodes` on `env`
    /// (through rlatte-envs' episode runner).
    pub fn evaluate(&mut self, env: &mut dyn Env) -> Result<EvalMetrics> {
        let observe = match self.frame {
            Some(_) => Observe::Pixels {
                frames: self.train.replay.frame_stack,
                resize: None,
            },
            None => Observe::State,
        };
        let mut returns = Vec::with_capacity(self.train.eval_episodes);
        for ep in 0..self.train.eval_episodes {
            let seed = mix(self.train.seed, 3, self.state.evals * 1_000_003 + ep as u64);
            let agent = &mut self.agent;
            let episode = run_episode(env, seed, observe, |obs| {
                let obs = match obs {
                    PolicyObs::Pixels(p) => ObsRef::Pixels(p),
                    PolicyObs::State(s) => ObsRef::State(s),
                };
                agent.act(obs, true)
            })?;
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

    /// Run until the env-step budget is used: train on `env`, evaluate on
    /// `eval_env`, report to `observer`, checkpoint through `sink`.
    pub fn run(
        &mut self,
        env: &mut dyn Env,
        eval_env: &mut dyn Env,
        observer: &mut dyn TrainObserver,
        sink: &mut dyn CheckpointSink,
    ) -> Result<TrainSummary> {
        let budget = Budget {
            env_steps: self.train.total_env_steps,
        };
        let mut stacker = self.stacker()?;
        let mut last_eval = None;
        let mut obs: Option<Observation> = None;
        let (mut ep_return, mut ep_steps, mut ep_start) = (0.0f64, 0u64, Instant::now());
        loop {
            let step = self.state.counter.agent_steps();
            if step >= self.state.next_eval_at {
                let m = self.evaluate(eval_env)?;
                observer.on_eval(&m);
                last_eval = Some(m);
                self.state.next_eval_at = step + self.train.eval_every_agent_steps;
            }
            if budget.exhausted(&self.state.counter) {
                break;
            }
            if self.stop.as_ref().is_some_and(StopFlag::is_raised) {
                self.state.mid_episode = obs.is_some();
                let ck = self.checkpoint();
                sink.save(&ck, &CheckpointKind::Interrupted)?;
                return Ok(TrainSummary {
                    agent_steps: self.state.counter.agent_steps(),
                    env_steps: self.state.counter.env_steps(),
                    episodes: self.state.episodes,
                    last_eval,
                    interrupted: true,
                });
            }
            if obs.is_none() {
                let ts = env.reset(mix(self.train.seed, 4, self.state.episodes))?;
                self.state.episodes += 1;
                self.replay.start_episode(&ts.observation)?;
                if let (Some(s), Some(f)) = (stacker.as_mut(), self.frame_of(&ts.observation)?) {
                    s.reset(f)?;
                }
                obs = Some(ts.observation);
                (ep_return, ep_steps, ep_start) = (0.0, 0, Instant::now());
            }
            if step >= self.train.init_steps && !self.replay.is_empty() {
                for _ in 0..self.train.updates_per_step {
                    let m = self.update_once(sink)?;
                    observer.on_update(&m, &self.state.counter);
                }
            }
            let action: Vec<f32> = if step < self.train.init_steps {
                (0..self.spec.action_dim())
                    .map(|_| self.explore_rng.gen_range(-1.0f32..=1.0))
                    .collect()
            } else {
                let o = match (&stacker, &obs) {
                    (Some(s), _) => ObsRef::Pixels(s.as_slice()),
                    (None, Some(o)) => ObsRef::State(&o.state),
                    (None, None) => unreachable!("an episode is open here"),
                };
                self.agent.act(o, false)?
            };
            let ts = env.step(&self.to_env_action(&action))?;
            self.replay.push(
                &action,
                ts.reward as f32,
                &ts.observation,
                ts.terminated,
                ts.truncated,
            )?;
            if let (Some(s), Some(f)) = (stacker.as_mut(), self.frame_of(&ts.observation)?) {
                s.push(f)?;
            }
            self.state.counter.advance();
            ep_return += ts.reward;
            ep_steps += 1;
            if ts.is_last() {
                let secs = ep_start.elapsed().as_secs_f64();
                observer.on_episode(&EpisodeMetrics {
                    episode: self.state.episodes - 1,
                    episode_return: ep_return,
                    agent_steps: ep_steps,
                    total_agent_steps: self.state.counter.agent_steps(),
                    total_env_steps: self.state.counter.env_steps(),
                    terminated: ts.terminated,
                    agent_steps_per_sec: if secs > 0.0 {
                        ep_steps as f64 / secs
                    } else {
                        0.0
                    },
                });
                obs = None;
                if let Some(at) = self.state.next_checkpoint_at {
                    if self.state.counter.agent_steps() >= at {
                        let every = self.train.checkpoint_every_agent_steps.unwrap_or(u64::MAX);
                        self.state.next_checkpoint_at =
                            Some(self.state.counter.agent_steps().saturating_add(every));
                        self.state.mid_episode = false;
                        let ck = self.checkpoint();
                        sink.save(&ck, &CheckpointKind::Periodic)?;
                    }
                }
            } else {
                self.spec.check_episode_length(ep_steps as usize)?;
                obs = Some(ts.observation);
            }
        }
        let step = self.state.counter.agent_steps();
        if self
            .state
            .next_eval_at
            .saturating_sub(self.train.eval_every_agent_steps)
            != step
        {
            let m = self.evaluate(eval_env)?;
            observer.on_eval(&m);
            last_eval = Some(m);
            self.state.next_eval_at = step + self.train.eval_every_agent_steps;
        }
        self.state.mid_episode = obs.is_some();
        let ck = self.checkpoint();
        sink.save(&ck, &CheckpointKind::Final)?;
        Ok(TrainSummary {
            agent_steps: self.state.counter.agent_steps(),
            env_steps: self.state.counter.env_steps(),
            episodes: self.state.episodes,
            last_eval,
            interrupted: false,
        })
    }

    fn update_once(&mut self, sink: &mut dyn CheckpointSink) -> Result<UpdateMetrics> {
        let mut samples = std::mem::take(&mut self.samples);
        let r = (|| {
            self.replay
                .sample_into(&mut self.sample_rng, self.sac.batch_size, &mut samples)?;
            let batch = self.agent.make_batch(&samples)?;
            self.agent.update(&batch)
        })();
        let positions = samples.positions.clone();
        self.samples = samples;
        match r {
            Err(SacError::NonFinite {
                update,
                quantity,
                value,
            }) => {
                self.state.mid_episode = true;
                let report = FailureReport {
                    update,
                    quantity: quantity.to_string(),
                    value,
                    batch_positions: positions,
                };
                let ck = self.checkpoint();
                sink.save(&ck, &CheckpointKind::Failure(report))?;
                Err(SacError::NonFinite {
                    update,
                    quantity,
                    value,
                })
            }
            other => other,
        }
    }
}
