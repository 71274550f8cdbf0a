//! `rlatte attention`: the paper's Figure 5. For N consecutive steps of one
//! deterministic evaluation episode, a PNG per step with six panels, left to
//! right: the newest input frame, x_f, x_g, the attention mask A, x̂_f and x
//! (each map as the mean over channels, or one chosen channel, min-max
//! normalised per panel, in a blue-to-yellow colour map), and
//! `attention_share.csv`: per step, the rms of x_f and of what the attention
//! branch adds to it (σ ⊙ x̂_f), with σ's size in the log.

use crate::device::DeviceArg;
use super::agent;
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use image::{Rgb, RgbImage};
use rlatte_sac::critic::ObsEncoder;
use rlatte_sac::{Augmentation, ObservationConfig};
use std::path::PathBuf;

/// Arguments of `rlatte attention`.
#[derive(Debug, clap::Args)]
pub struct AttentionArgs {
    #[command(flatten)]
    pub device: DeviceArg,
    /// Run folder of an R-LAtte agent.
    #[arg(long, value_name = "DIR")]
    run_dir: PathBuf,
    /// Output folder for step_<t>.png.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Consecutive steps to draw, from the start of the episode.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Draw this channel of every map instead of the channel mean.
    #[arg(long)]
    channel: Option<usize>,
    /// Side of each panel in pixels.
    #[arg(long, default_value_t = 128)]
    panel: u32,
    /// Seed of the episode.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
}

/// A `[1, C, h, w]` map as `h × w` values (channel mean or one channel).
fn reduce(t: &Tensor, channel: Option<usize>) -> Result<(usize, usize, Vec<f32>)> {
    let t = t.squeeze(0)?;
    let (c, h, w) = t.dims3()?;
    let m = match channel {
        Some(k) if k >= c => bail!("--channel {k}: the maps have {c} channels"),
        Some(k) => t.narrow(0, k, 1)?.squeeze(0)?,
        None => t.mean(0)?,
    };
    Ok((h, w, m.flatten_all()?.to_vec1::<f32>()?))
}

fn colour(v: f32) -> Rgb<u8> {
    // A short blue → green → yellow ramp (viridis-like end points).
    let stops = [(68.0, 1.0, 84.0), (59.0, 82.0, 139.0), (33.0, 145.0, 140.0), (94.0, 201.0, 98.0), (253.0, 231.0, 37.0)];
    let x = v.clamp(0.0, 1.0) * (stops.len() - 1) as f32;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f32;
    let (a, b) = (stops[i], stops[i + 1]);
    let mix = |p: f32, q: f32| (p + (q - p) * f).round() as u8;
    Rgb([mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2)])
}

fn paste(canvas: &mut RgbImage, x0: u32, size: u32, h: usize, w: usize, px: impl Fn(usize, usize) -> Rgb<u8>) {
    for y in 0..size {
        for x in 0..size {
            let sy = (y as usize * h) / size as usize;
            let sx = (x as usize * w) / size as usize;
            canvas.put_pixel(x0 + x, y, px(sy, sx));
        }
    }
}

/// Run the command.
pub fn run(args: &AttentionArgs) -> Result<()> {
    if args.steps == 0 || args.panel == 0 {
        bail!("--steps and --panel must be at least 1");
    }
    let device = args.device.device.open()?;
    let (mut la, mut env) = agent::load(&args.run_dir, &device, false)?;
    let (aug, rlatte) = match &la.cfg.sac.observation {
        ObservationConfig::Pixels(p) => (p.augmentation, matches!(p.encoder, rlatte_encoder::EncoderConfig::RLatte(_))),
        ObservationConfig::State => (Augmentation::None, false),
    };
    if !rlatte {
        bail!("{} is not an R-LAtte run: attention maps exist only for the rlatte encoder", args.run_dir.display());
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let frame = env.spec().pixels.context("the environment renders no pixels")?;
    let k = la.frame_stack;
    let size = la.cfg.env.image_size;
    let p = args.panel;
    let mut written = 0usize;
    let channel = args.channel;
    let out = args.out.clone();
    let steps = args.steps;
    // Borrow the encoder through a raw clone of the agent's critic encoder.
    let encoder = match la.agent.critic().encoder() {
        ObsEncoder::Pixels(e) => e.clone(),
        ObsEncoder::State { .. } => bail!("the agent has no pixel encoder"),
    };
    // how much the attention branch adds: rms of x_f and of x − x_f = σ ⊙ x̂_f
    let mut shares = String::from("step,rms_x_f,rms_sigma_x_hat_f\n");
    let rms = |t: &Tensor| -> Result<f32> { Ok(t.sqr()?.mean_all()?.sqrt()?.to_scalar::<f32>()?) };
    let _ = la.episode(&mut *env, args.seed, |view| {
        if view.t >= steps {
            return Ok(());
        }
        let stacked = view.stacked.context("no stacked pixels")?;
        // The evaluation view of the observation: centre crop with crop augmentation.
        let (obs, h, w) = match aug {
            Augmentation::Crop { size: s } => (
                rlatte_envs::wrappers::image_ops::center_crop(stacked, 3 * k, frame.height, frame.width, s, s)?,
                s,
                s,
            ),
            _ => (stacked.to_vec(), frame.height, frame.width),
        };
        let _ = size;
        let t = Tensor::from_vec(obs.clone(), (1, 3 * k, h, w), &device)?.to_dtype(candle_core::DType::F32)?;
        let maps = encoder.forward_maps(&t)?;
        let added = (&maps.x - &maps.x_f)?;
        shares.push_str(&format!("{},{},{}\n", view.t, rms(&maps.x_f)?, rms(&added)?));
        let mut canvas = RgbImage::new(6 * p, p);
        // Newest frame: the last 3 channels.
        let newest = &obs[(k - 1) * 3 * h * w..];
        paste(&mut canvas, 0, p, h, w, |y, x| {
            let i = y * w + x;
            Rgb([newest[i], newest[h * w + i], newest[2 * h * w + i]])
        });
        for (j, m) in [&maps.x_f, &maps.x_g, &maps.attention, &maps.x_hat_f, &maps.x].into_iter().enumerate() {
            let (mh, mw, v) = reduce(m, channel)?;
            let (lo, hi) = v.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
            let span = if hi - lo > 1e-12 { hi - lo } else { 1.0 };
            paste(&mut canvas, (j as u32 + 1) * p, p, mh, mw, |y, x| colour((v[y * mw + x] - lo) / span));
        }
        let path = out.join(format!("step_{:03}.png", view.t));
        crate::atomic_file::write_png(&path, &canvas)?;
        written += 1;
        Ok(())
    })?;
    let stats = args.out.join("attention_share.csv");
    crate::atomic_file::write(&stats, &shares)?;
    if let Some(sigma) = encoder.trunk().sigma() {
        let v = sigma.flatten_all()?.to_vec1::<f32>()?;
        let mean_abs = v.iter().map(|x| x.abs()).sum::<f32>() / v.len().max(1) as f32;
        let max_abs = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        tracing::info!("σ: mean |σ| {mean_abs:.3e}, max |σ| {max_abs:.3e} over {} channels", v.len());
    }
    tracing::info!(
        "wrote {written} grids (frame, x_f, x_g, A, x̂_f, x) to {} and the rms of x_f and σ ⊙ x̂_f per step to {}",
        args.out.display(),
        stats.display()
    );
    Ok(())
}
