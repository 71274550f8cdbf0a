//! `rlatte eval`: evaluate the latest checkpoint of a run with the
//! deterministic policy; optionally write the first episode as an animated GIF.
//! SAC runs (every encoder) act through [`super::agent`], Dreamer runs through
//! [`super::dreamer::load`] and rlatte-dreamer's evaluation episode; the
//! report and the GIF are the same for both.

use super::agent;
use crate::commands::common::chw_to_rgb;
use crate::device::DeviceArg;
use crate::run_dir::files;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};
use rand::SeedableRng;
use rlatte_envs::PixelShape;
use std::path::{Path, PathBuf};

/// Arguments of `rlatte eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub device: DeviceArg,
    /// Run folder made by `rlatte train` (SAC or Dreamer).
    #[arg(long, value_name = "DIR")]
    run_dir: PathBuf,
    /// Episodes [default: the run's train.eval_episodes].
    #[arg(long)]
    episodes: Option<usize>,
    /// Write the first episode as an animated GIF (what the agent sees, at the env's frame size).
    #[arg(long, value_name = "FILE.gif")]
    video: Option<PathBuf>,
    /// Seed of the first evaluation episode (episode i uses seed + i); a
    /// Dreamer agent's posterior also draws its noise from it.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
}

/// What an evaluation produced, whichever the agent.
struct Evaluation {
    checkpoint: PathBuf,
    env_steps: u64,
    episodes: usize,
    returns: Vec<f64>,
    /// The first episode's frames when a video is asked for.
    frames: Vec<RgbaImage>,
    /// Time between two agent steps (the GIF's frame delay, clamped).
    delay_ms: f64,
}

/// Run the command.
pub fn run(args: &EvalArgs) -> Result<()> {
    if args.episodes == Some(0) {
        bail!("--episodes must be at least 1");
    }
    if let Some(v) = &args.video {
        if v.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() != Some("gif") {
            bail!("--video writes a GIF: give a file name ending in .gif");
        }
    }
    let device = args.device.device.open()?;
    let dreamer = crate::config::dreamer::is_dreamer_run(&args.run_dir.join(files::CONFIG));
    let ev = if dreamer {
        eval_dreamer(args, &device)?
    } else {
        eval_sac(args, &device)?
    };
    report(args, ev)
}

/// The time between two agent steps in ms, clamped to what GIF viewers show.
fn frame_delay_ms(control_timestep: f64, action_repeat: f64) -> f64 {
    (control_timestep * action_repeat * 1000.0).clamp(20.0, 200.0)
}

/// Append the CHW frame `px` to `frames` (nothing without a pixel shape).
fn record(frames: &mut Vec<RgbaImage>, px: &[u8], shape: Option<PixelShape>) {
    if let Some(shape) = shape {
        frames.push(image::DynamicImage::ImageRgb8(chw_to_rgb(px, shape)).to_rgba8());
    }
}

fn eval_sac(args: &EvalArgs, device: &Device) -> Result<Evaluation> {
    let (mut la, mut env) = agent::load(&args.run_dir, device, args.video.is_some())?;
    let episodes = args.episodes.unwrap_or(la.cfg.train.eval_episodes).max(1);
    let spec = env.spec().clone();
    let mut frames = Vec::new();
    let mut returns = Vec::with_capacity(episodes);
    for ep in 0..episodes {
        let recording = ep == 0 && args.video.is_some();
        let ret = la.episode(&mut *env, args.seed + ep as u64, |view| {
            if let (true, Some(px)) = (recording, view.ts.observation.pixels.as_deref()) {
                record(&mut frames, px, spec.pixels);
            }
            Ok(())
        })?;
        tracing::debug!("episode {ep}: return {ret:.2}");
        returns.push(ret);
    }
    Ok(Evaluation {
        delay_ms: frame_delay_ms(spec.control_timestep, la.cfg.train.action_repeat as f64),
        checkpoint: la.checkpoint,
        env_steps: la.env_steps,
        episodes,
        returns,
        frames,
    })
}

fn eval_dreamer(args: &EvalArgs, device: &Device) -> Result<Evaluation> {
    let (ld, mut env) = super::dreamer::load(&args.run_dir, device)?;
    let episodes = args.episodes.unwrap_or(ld.cfg.train.eval_episodes).max(1);
    let spec = env.spec().clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let mut frames = Vec::new();
    let mut returns = Vec::with_capacity(episodes);
    for ep in 0..episodes {
        let recording = ep == 0 && args.video.is_some();
        let summary = rlatte_dreamer::eval_episode(
            &ld.agent,
            &mut *env,
            args.seed + ep as u64,
            &mut rng,
            |px| {
                if recording {
                    record(&mut frames, px, spec.pixels);
                }
                Ok(())
            },
        )?;
        tracing::debug!("episode {ep}: return {:.2}", summary.episode_return);
        returns.push(summary.episode_return);
    }
    Ok(Evaluation {
        delay_ms: frame_delay_ms(spec.control_timestep, ld.cfg.train.action_repeat as f64),
        checkpoint: ld.checkpoint,
        env_steps: ld.env_steps,
        episodes,
        returns,
        frames,
    })
}

fn report(args: &EvalArgs, ev: Evaluation) -> Result<()> {
    let n = ev.returns.len() as f64;
    let mean = ev.returns.iter().sum::<f64>() / n;
    let std = (ev.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    println!(
        "{}: checkpoint {} (env step {}): return {mean:.2} ± {std:.2} over {} episodes",
        args.run_dir.display(),
        ev.checkpoint.display(),
        ev.env_steps,
        ev.episodes
    );
    if let Some(path) = &args.video {
        write_gif(path, ev.frames, ev.delay_ms)?;
    }
    Ok(())
}

fn write_gif(path: &Path, frames: Vec<RgbaImage>, delay_ms: f64) -> Result<()> {
    if frames.is_empty() {
        bail!("the environment returned no frames to record");
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    let delay = Delay::from_numer_denom_ms(delay_ms.round() as u32, 1);
    let count = frames.len();
    crate::atomic_file::write_with(path, |w| {
        let mut enc = GifEncoder::new_with_speed(w, 10);
        enc.set_repeat(Repeat::Infinite)?;
        enc.encode_frames(frames.into_iter().map(|f| Frame::from_parts(f, 0, 0, delay)))
            .with_context(|| format!("cannot encode {} as a GIF", path.display()))
    })?;
    tracing::info!("wrote {} ({count} frames)", path.display());
    Ok(())
}
