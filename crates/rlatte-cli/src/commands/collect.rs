//! `rlatte collect`: roll out a trained agent and store its transitions, with
//! rendered pixels, in rlatte-sac's replay format — the behaviour-cloning
//! dataset of the paper's Appendix A.
//!
//! The expert may observe state (SAC:State, the practical default: cheap to
//! train) while the task renders pixels for the dataset, or pixels (it then
//! sees its own observation pipeline: area-resized to `env.image_size`, or
//! the raw render with crop augmentation). The dataset always stores the raw
//! render (`env.render`, 100×100 by default) so behaviour cloning can crop it
//! (RAD) or centre-crop it to the encoder input. Frames are stacked oldest
//! first, as in training. The file is written atomically; a JSON sidecar
//! (`<out>.json`) records where the data came from and the expert's returns.

use crate::device::DeviceArg;
use crate::bc_files::CollectMeta;
use crate::commands::agent;
use crate::envs;
use anyhow::{bail, Context, Result};
use rlatte_envs::wrappers::ActionRepeat;
use rlatte_envs::{Env, Episode, Observation, Observe, PolicyObs};
use rlatte_sac::{ObsRef, ObservationConfig, ReplayBuffer, ReplayConfig, ReplayLayout};
use std::path::PathBuf;

/// Flags of `rlatte collect`.
#[derive(Debug, Clone, clap::Args)]
pub struct CollectArgs {
    #[command(flatten)]
    pub device: DeviceArg,
    /// Run folder of the trained expert (its latest checkpoint is used).
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// Transitions (agent steps) to store [paper: 100000].
    #[arg(long, default_value_t = 100_000)]
    pub transitions: usize,
    /// Replay file to write.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Seed of the first episode (episode i uses seed + i).
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    /// Act with sampled actions instead of the deterministic tanh(μ).
    #[arg(long)]
    pub stochastic: bool,
}

/// Run `rlatte collect`.
pub fn run(args: &CollectArgs) -> Result<()> {
    if args.transitions == 0 {
        bail!("--transitions must be at least 1");
    }
    let device = args.device.device.open()?;
    let (mut loaded, _) = agent::load(&args.run_dir, &device, true)?;
    let cfg = loaded.cfg.clone();
    // The dataset's env: task (rendering) and action repeat, no resize.
    let mut env = ActionRepeat::new(envs::dmc(&cfg, true)?, cfg.train.action_repeat as usize)?;
    let spec = env.spec().clone();
    let frame = spec
        .pixels
        .context("the task renders no pixels; check env.render in the run's config")?;
    let pixel_expert = matches!(cfg.sac.observation, ObservationConfig::Pixels(_));
    let agent_size = cfg.stored_size();
    let k = loaded.frame_stack;
    // the expert sees its own observation pipeline (area-resized to the
    // stored size), the dataset the raw render
    let observe = if pixel_expert {
        Observe::Pixels {
            frames: k,
            resize: Some((agent_size, agent_size)),
        }
    } else {
        Observe::State
    };

    let replay_cfg = ReplayConfig {
        capacity: args.transitions,
        frame_stack: k,
        frame_headroom: 0.1,
    };
    let layout = ReplayLayout {
        frame: Some(frame),
        state_dim: spec.state_dim,
        action_dim: spec.action_dim(),
    };
    let mut replay = ReplayBuffer::new(&replay_cfg, layout)?;
    let mut returns = Vec::new();
    let mut stored = 0usize;
    let mut episode = 0u64;
    tracing::info!(
        "collecting {} transitions of {} with the {} expert at {} env steps ({})",
        args.transitions,
        cfg.env.task,
        if pixel_expert { "pixel" } else { "state" },
        loaded.env_steps,
        loaded.checkpoint.display()
    );
    while stored < args.transitions {
        let mut ep = Episode::start(&mut env, args.seed + episode, observe)?;
        let first = ep.time_step().observation.clone();
        replay.start_episode(&Observation {
            pixels: Some(first.pixels.context("reset returned no pixels")?),
            ..first
        })?;
        loop {
            let obs = match ep.observation() {
                PolicyObs::Pixels(p) => ObsRef::Pixels(p),
                PolicyObs::State(s) => ObsRef::State(s),
            };
            let action: Vec<f32> = loaded
                .agent
                .act(obs, !args.stochastic)?
                .iter()
                .map(|a| a.clamp(-1.0, 1.0))
                .collect();
            let ts = ep.step(&mut env, &action)?;
            let px = ts
                .observation
                .pixels
                .clone()
                .context("step returned no pixels")?;
            replay.push(
                &action,
                ts.reward as f32,
                &Observation {
                    state: ts.observation.state.clone(),
                    pixels: Some(px),
                },
                ts.terminated,
                ts.truncated,
            )?;
            stored += 1;
            let ret = ep.episode_return();
            if ep.is_over() {
                returns.push(ret);
                tracing::info!(
                    "episode {episode}: return {ret:.1} ({stored}/{} transitions)",
                    args.transitions
                );
                break;
            }
            if stored == args.transitions {
                tracing::info!("episode {episode} cut at {stored} transitions (return so far {ret:.1}, not counted)");
                break;
            }
        }
        episode += 1;
    }
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    replay.save(&args.out)?;
    let mean_return = if returns.is_empty() {
        f64::NAN
    } else {
        returns.iter().sum::<f64>() / returns.len() as f64
    };
    let meta = CollectMeta {
        run_dir: args.run_dir.clone(),
        checkpoint: loaded.checkpoint.clone(),
        expert_env_steps: loaded.env_steps,
        expert_observation: if pixel_expert { "pixels" } else { "state" }.to_string(),
        task: cfg.env.task.to_string(),
        action_repeat: cfg.train.action_repeat,
        frame: (frame.channels, frame.height, frame.width),
        frame_stack: k,
        transitions: stored,
        complete_episodes: returns.len(),
        mean_return: Some(mean_return).filter(|m| m.is_finite()),
        returns,
        stochastic: args.stochastic,
    };
    meta.write_for(&args.out)?;
    let sidecar = CollectMeta::path_of(&args.out);
    tracing::info!(
        "wrote {} ({} transitions, {} complete episodes, mean return {:.1}) and {}",
        args.out.display(),
        stored,
        meta.complete_episodes,
        mean_return,
        sidecar.display()
    );
    Ok(())
}

