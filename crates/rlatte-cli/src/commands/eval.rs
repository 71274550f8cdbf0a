//! `rlatte eval`: evaluate the latest checkpoint of a run with the
//! deterministic policy; optionally write the first episode as an animated GIF.

use crate::device::DeviceArg;
use super::agent;
use crate::commands::common::chw_to_rgb;
use anyhow::{bail, Context, Result};
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};
use std::path::PathBuf;

/// Arguments of `rlatte eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub device: DeviceArg,
    /// Run folder made by `rlatte train`.
    #[arg(long, value_name = "DIR")]
    run_dir: PathBuf,
    /// Episodes [default: the run's train.eval_episodes].
    #[arg(long)]
    episodes: Option<usize>,
    /// Write the first episode as an animated GIF (what the agent sees, at the env's frame size).
    #[arg(long, value_name = "FILE.gif")]
    video: Option<PathBuf>,
    /// Seed of the first evaluation episode (episode i uses seed + i).
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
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
    let (mut la, mut env) = agent::load(&args.run_dir, &device, args.video.is_some())?;
    let episodes = args.episodes.unwrap_or(la.cfg.train.eval_episodes).max(1);
    let spec = env.spec().clone();
    let delay_ms = (spec.control_timestep * la.cfg.train.action_repeat as f64 * 1000.0).clamp(20.0, 200.0);
    let mut frames: Vec<RgbaImage> = Vec::new();
    let mut returns = Vec::with_capacity(episodes);
    for ep in 0..episodes {
        let record = ep == 0 && args.video.is_some();
        let ret = la.episode(&mut *env, args.seed + ep as u64, |view| {
            if record {
                if let (Some(px), Some(shape)) = (view.ts.observation.pixels.as_deref(), spec.pixels) {
                    frames.push(image::DynamicImage::ImageRgb8(chw_to_rgb(px, shape)).to_rgba8());
                }
            }
            Ok(())
        })?;
        tracing::debug!("episode {ep}: return {ret:.2}");
        returns.push(ret);
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    println!(
        "{}: checkpoint {} (env step {}): return {mean:.2} ± {std:.2} over {episodes} episodes",
        args.run_dir.display(),
        la.checkpoint.display(),
        la.env_steps
    );
    if let Some(path) = &args.video {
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
    }
    Ok(())
}
