//! Loading a trained agent from a run folder (its latest checkpoint, without
//! the replay) and acting with it episode by episode through rlatte-envs'
//! episode runner, which stacks frames the way the trainer does.
//! Shared by `eval`, `attention` and `collect`; the agent computes as the
//! run's configuration says (`sac.compute`: the precision it trained with).

use crate::config::{load_run_config, ExperimentConfig};
use crate::envs;
use crate::run_dir::{files, RunDir};
use anyhow::{Context, Result};
use candle_core::Device;
use rlatte_envs::{Env, Episode, Observe, PixelShape, PolicyObs, TimeStep};
use rlatte_sac::checkpoint::read_checkpoint_agent;
use rlatte_sac::{AgentObsSpec, DirCheckpointSink, ObsRef, ObservationConfig, SacAgent};
use std::path::{Path, PathBuf};

/// A trained agent with the configuration of its run.
pub struct LoadedAgent {
    /// The run's configuration.
    pub cfg: ExperimentConfig,
    /// The agent, in evaluation use.
    pub agent: SacAgent,
    /// The checkpoint folder it came from.
    pub checkpoint: PathBuf,
    /// Env steps of training at that checkpoint.
    pub env_steps: u64,
    /// Frames stacked per observation.
    pub frame_stack: usize,
}

/// Load the latest checkpoint of the run in `dir` and build its environment
/// (rendering even for a state agent when `render` is set, e.g. for a video).
pub fn load(dir: &Path, device: &Device, render: bool) -> Result<(LoadedAgent, Box<dyn Env>)> {
    let run = RunDir::open(dir)?;
    if crate::config::dreamer::is_dreamer_run(&run.file(files::CONFIG)) {
        anyhow::bail!(
            "{} is a Dreamer run: `attention` and `collect` take SAC runs only \
             (`rlatte eval` evaluates it; its eval.csv holds the evaluations made during training)",
            dir.display()
        );
    }
    let cfg = load_run_config(&run.file(files::CONFIG))?;
    let ckpt = DirCheckpointSink::latest(&run.checkpoints())?.with_context(|| {
        format!(
            "{} has no checkpoint yet; train it first (`rlatte train --resume {}`)",
            dir.display(),
            dir.display()
        )
    })?;
    // through the checkpoint format's owner, with its version check
    let rlatte_sac::LoadedCheckpoint { meta, tensors, .. } =
        read_checkpoint_agent(&ckpt, device)
            .with_context(|| format!("cannot read checkpoint {}", ckpt.display()))?;
    // act with the arithmetic the run's config.ron gives (checkpoints written
    // before `sac.compute` existed say fp32 whatever the run trained with)
    let mut meta = meta;
    meta.sac.compute = cfg.sac.compute;
    let env = envs::build_with(&cfg, render)?;
    let spec = env.spec().clone();
    let k = meta.train.replay.frame_stack;
    let obs_spec = match &meta.sac.observation {
        ObservationConfig::Pixels(_) => {
            let f = spec
                .pixels
                .context("the run's agent observes pixels but its environment renders none")?;
            AgentObsSpec::Pixels(PixelShape {
                channels: f.channels * k,
                ..f
            })
        }
        ObservationConfig::State => AgentObsSpec::State(spec.state_dim),
    };
    let mut agent = SacAgent::new(
        &meta.sac,
        obs_spec,
        spec.action_dim(),
        meta.train.seed,
        device,
    )?;
    agent
        .load_state(&tensors, &meta.agent)
        .with_context(|| format!("cannot load {}", ckpt.display()))?;
    Ok((
        LoadedAgent {
            cfg,
            agent,
            checkpoint: ckpt,
            env_steps: meta.trainer.counter.env_steps(),
            frame_stack: k,
        },
        env,
    ))
}

/// What each step of an episode shows the caller.
pub struct StepView<'a> {
    /// Index of the agent step.
    pub t: usize,
    /// The time step the env returned (after the action).
    pub ts: &'a TimeStep,
    /// The stacked observation the agent acted on (pixels only).
    pub stacked: Option<&'a [u8]>,
}

impl LoadedAgent {
    /// Run one deterministic episode from `seed`; `each` sees the observation
    /// before every action (`t`, the time step, the stacked pixels). Returns the return.
    pub fn episode(
        &mut self,
        env: &mut dyn Env,
        seed: u64,
        mut each: impl FnMut(StepView<'_>) -> Result<()>,
    ) -> Result<f64> {
        let observe = if self.pixels() {
            Observe::Pixels {
                frames: self.frame_stack,
                resize: None,
            }
        } else {
            Observe::State
        };
        let mut ep = Episode::start(env, seed, observe)?;
        while !ep.is_over() {
            each(StepView {
                t: ep.steps(),
                ts: ep.time_step(),
                stacked: ep.stacked(),
            })?;
            let obs = match ep.observation() {
                PolicyObs::Pixels(p) => ObsRef::Pixels(p),
                PolicyObs::State(s) => ObsRef::State(s),
            };
            let a = self.agent.act(obs, true)?;
            ep.step(env, &a)?;
        }
        Ok(ep.episode_return())
    }

    /// Whether the agent observes pixels.
    pub fn pixels(&self) -> bool {
        matches!(self.cfg.sac.observation, ObservationConfig::Pixels(_))
    }
}
