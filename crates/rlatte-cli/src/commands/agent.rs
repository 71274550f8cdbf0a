//! Loading a trained agent from a run folder (its latest checkpoint, without
//! the replay) and acting with it episode by episode, stacking frames the way
//! the trainer does (oldest first, the first frame repeated after a reset).
//! Shared by `eval`, `attention` and `collect`; the convolutions run at the
//! precision the run trained with (`compute.conv_precision`).

use crate::config::{load_run_config, ExperimentConfig};
use crate::envs;
use crate::run_dir::{files, RunDir};
use anyhow::{Context, Result};
use candle_core::Device;
use rlatte_envs::{Env, PixelShape, TimeStep};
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
            "{} is a Dreamer run: `eval`, `attention` and `collect` take SAC runs only for now \
             (its eval.csv holds the evaluations made during training)",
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
    // act with the arithmetic the run trained with
    rlatte_nn::kernels::set_conv_precision(cfg.compute.conv_precision);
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

/// The last `k` frames, oldest first.
pub struct Stacker {
    k: usize,
    frame_len: usize,
    /// `[3k, h, w]` u8.
    pub data: Vec<u8>,
}

impl Stacker {
    /// An empty stack of `k` frames of `frame_len` bytes.
    pub fn new(k: usize, frame_len: usize) -> Self {
        Self {
            k,
            frame_len,
            data: vec![0; k * frame_len],
        }
    }

    /// Fill every slot with `frame` (after a reset).
    pub fn reset(&mut self, frame: &[u8]) {
        for i in 0..self.k {
            self.data[i * self.frame_len..(i + 1) * self.frame_len].copy_from_slice(frame);
        }
    }

    /// Drop the oldest frame and append `frame`.
    pub fn push(&mut self, frame: &[u8]) {
        self.data.copy_within(self.frame_len.., 0);
        let n = self.data.len();
        self.data[n - self.frame_len..].copy_from_slice(frame);
    }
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
        let spec = env.spec().clone();
        let mut ts = env.reset(seed)?;
        let mut stacker = spec
            .pixels
            .filter(|_| self.pixels())
            .map(|f| Stacker::new(self.frame_stack, f.len()));
        if let (Some(s), Some(px)) = (stacker.as_mut(), ts.observation.pixels.as_deref()) {
            s.reset(px);
        }
        let mut ret = 0.0;
        let mut t = 0usize;
        loop {
            each(StepView {
                t,
                ts: &ts,
                stacked: stacker.as_ref().map(|s| s.data.as_slice()),
            })?;
            let obs = match &stacker {
                Some(s) => ObsRef::Pixels(&s.data),
                None => ObsRef::State(&ts.observation.state),
            };
            let a = self.agent.act(obs, true)?;
            // The agent acts in [-1, 1]; map to the env's bounds.
            let a = spec.action_from_unit(&a);
            ts = env.step(&a)?;
            ret += ts.reward;
            t += 1;
            if let (Some(s), Some(px)) = (stacker.as_mut(), ts.observation.pixels.as_deref()) {
                s.push(px);
            }
            if ts.is_last() || t > spec.max_episode_steps.max(1) {
                break;
            }
        }
        Ok(ret)
    }

    /// Whether the agent observes pixels.
    pub fn pixels(&self) -> bool {
        matches!(self.cfg.sac.observation, ObservationConfig::Pixels(_))
    }
}
