//! `rlatte rollout`: one episode of a task with uniform random or given
//! actions, written as JSON lines by rlatte-envs' trajectory writer;
//! optionally every rendered frame as a PNG.

use anyhow::{Context, Result};
use rlatte_envs::dmc::{DmcConfig, DmcEnv};
use rlatte_envs::render::RenderConfig;
use rlatte_envs::task::Task;
use rlatte_envs::trajectory::{read_actions, rollout, ActionSource};
use rlatte_envs::{EnvError, PixelShape};
use std::path::PathBuf;

/// Arguments of `rlatte rollout`.
#[derive(Debug, clap::Args)]
pub struct RolloutArgs {
    /// Task, e.g. walker_walk.
    #[arg(long, default_value = "cartpole_swingup")]
    task: Task,
    /// Seed of the reset (and of the uniform actions).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Control steps (the episode stops earlier at its time limit).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Output JSON-lines file.
    #[arg(long, default_value = "traj.jsonl")]
    out: PathBuf,
    /// Actions to apply, one JSON array per line (default: uniform random).
    #[arg(long, value_name = "FILE")]
    actions: Option<PathBuf>,
    /// Write each step's rendered frame as DIR/frame_<t>.png.
    #[arg(long, value_name = "DIR")]
    frames: Option<PathBuf>,
    /// Frame size in pixels when --frames is given.
    #[arg(long, default_value_t = 100)]
    size: usize,
}

/// Roll out and write the files.
pub fn run(args: &RolloutArgs) -> Result<()> {
    let task = args.task;
    let actions = match &args.actions {
        Some(p) => {
            let f = std::fs::File::open(p)
                .with_context(|| format!("cannot open the actions file {}", p.display()))?;
            ActionSource::List(
                read_actions(std::io::BufReader::new(f), args.steps)
                    .with_context(|| format!("in {}", p.display()))?,
            )
        }
        None => ActionSource::Uniform,
    };
    let render = args.frames.as_ref().map(|_| RenderConfig {
        width: args.size,
        height: args.size,
        ..RenderConfig::default()
    });
    let mut env = DmcEnv::new(&DmcConfig {
        task,
        models_dir: None,
        render,
    })
    .context("cannot create the environment (run `cargo xtask setup` if the models are missing)")?;
    if let Some(dir) = &args.frames {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
    }
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    let frames_dir = args.frames.clone();
    let mut sink = move |t: usize, px: &[u8], shape: PixelShape| -> Result<(), EnvError> {
        let dir = frames_dir.as_ref().expect("sink only with --frames");
        let img = crate::commands::common::chw_to_rgb(px, shape);
        crate::atomic_file::write_png(&dir.join(format!("frame_{t:04}.png")), &img)
            .map_err(|e| EnvError::Other(format!("writing a frame: {e:#}")))
    };
    // written whole or not at all: a failed or interrupted rollout leaves no
    // partial trajectory under the name
    let summary = crate::atomic_file::write_with(&args.out, |out| {
        Ok(rollout(
            &mut env,
            args.seed,
            args.steps,
            &actions,
            out,
            if args.frames.is_some() { Some(&mut sink) } else { None },
        )?)
    })?;
    tracing::info!(
        "{task}: {} steps, return {:.3}{}, wrote {}",
        summary.steps,
        summary.total_reward,
        if summary.truncated { " (time limit)" } else { "" },
        args.out.display()
    );
    Ok(())
}
