//! Pieces shared by several commands: the experiment flags and how they
//! become configuration overrides, and [`chw_to_rgb`] (a channels-first
//! frame as an image, for `eval`'s GIF and `rollout`'s PNGs).

use crate::config::{self, AgentKind, EncoderKind, ExperimentConfig, Request};
use anyhow::{anyhow, Result};
use rlatte_encoder::Variant;
use rlatte_envs::task::Task;
use rlatte_nn::kernels::ConvPrecision;
use rlatte_sac::{Augmentation, AugmentationKind};
use std::path::PathBuf;

/// Flags that choose and override an experiment's configuration.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ExperimentFlags {
    /// Task, e.g. cartpole_swingup, walker_walk, cheetah_run, finger_spin,
    /// reacher_easy, ball_in_cup_catch, hopper_stand [default: cartpole_swingup].
    #[arg(long)]
    pub task: Option<Task>,
    /// Encoder and observation kind [default: rlatte].
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderKind>,
    /// R-LAtte variant: full, stack-then-encode, hadamard-before, hadamard-after, add, concat
    /// (sets `sac.observation.encoder.variant`, after any `--config` file).
    #[arg(long)]
    pub variant: Option<Variant>,
    /// Augmentation of sampled batches: none, crop (RAD: render size →
    /// env.image_size; centre crop at evaluation) or shift (DrQ: pad 4, crop
    /// back) [default: none].
    #[arg(long)]
    pub aug: Option<AugmentationKind>,
    /// Seed [default: 1].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Training budget in env steps [default: 500000].
    #[arg(long)]
    pub env_steps: Option<u64>,
    /// The whole agent [default: sac]: `drq` layers configs/agents/drq.ron
    /// (SAC-AE encoder, random shifts, K = M = 2 augmented copies) after the task's file.
    #[arg(long, value_enum)]
    pub agent: Option<AgentKind>,
    /// Convolution arithmetic, f32 or bf16 [default: f32]; bf16 is experimental (AMX).
    #[arg(long)]
    pub conv_precision: Option<ConvPrecision>,
    /// A RON file overlaid on the base and task configuration (any subset of fields).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

impl ExperimentFlags {
    /// The configuration request these flags make.
    pub fn request(&self) -> Result<Request> {
        let mut req = Request {
            config_file: self.config.clone(),
            ..Request::default()
        };
        if let Some(task) = self.task {
            req.flags.set("--task", "env.task", task.name().into());
        }
        req.encoder = self.encoder;
        req.agent = self.agent;
        if self.encoder == Some(EncoderKind::State)
            && (self.variant.is_some() || self.aug.is_some())
        {
            return Err(anyhow!(
                "--encoder state has no image encoder: drop --variant and --aug"
            ));
        }
        if self.variant.is_some() && self.encoder == Some(EncoderKind::Pixel) {
            return Err(anyhow!(
                "--variant is an R-LAtte variant: use --encoder rlatte (the default)"
            ));
        }
        if let Some(v) = self.variant {
            // a flag: it overrides the layered encoder settings, --config included
            let ident = ron::to_string(&v).map_err(|e| anyhow!("--variant: {e}"))?;
            req.flags
                .set("--variant", "sac.observation.encoder.variant", ident);
        }
        if let Some(a) = self.aug {
            let v = match a {
                AugmentationKind::None => "None".to_string(),
                AugmentationKind::Crop => config::CROP_TO_IMAGE_SIZE.to_string(),
                AugmentationKind::Shift => {
                    ron::to_string(&Augmentation::DRQ_SHIFT).map_err(|e| anyhow!("--aug: {e}"))?
                }
            };
            req.flags.set("--aug", "sac.observation.augmentation", v);
        }
        if let Some(s) = self.seed {
            req.flags.set("--seed", "train.seed", s.to_string());
        }
        if let Some(p) = self.conv_precision {
            let ident = ron::to_string(&p).map_err(|e| anyhow!("--conv-precision: {e}"))?;
            req.flags
                .set("--conv-precision", "sac.compute.precision", ident);
        }
        if let Some(s) = self.env_steps {
            req.flags
                .set("--env-steps", "train.total_env_steps", s.to_string());
        }
        Ok(req)
    }

    /// Compose and validate the configuration these flags ask for.
    pub fn resolve(&self) -> Result<ExperimentConfig> {
        let req = self.request()?;
        Ok(config::compose(&req)?.0)
    }
}

/// A channels-first RGB frame (`[3, H, W]` u8) as an image.
pub fn chw_to_rgb(px: &[u8], shape: rlatte_envs::PixelShape) -> image::RgbImage {
    let (h, w) = (shape.height, shape.width);
    let plane = h * w;
    image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        image::Rgb([px[i], px[plane + i], px[2 * plane + i]])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aug_and_conv_precision_flags_set_the_library_configs() {
        let flags = |aug: AugmentationKind| ExperimentFlags {
            encoder: Some(EncoderKind::Pixel),
            aug: Some(aug),
            conv_precision: Some(ConvPrecision::Bf16),
            ..ExperimentFlags::default()
        };
        let want = [
            (AugmentationKind::None, Augmentation::None),
            (AugmentationKind::Crop, Augmentation::Crop { size: 84 }),
            (AugmentationKind::Shift, Augmentation::DRQ_SHIFT),
        ];
        for (kind, aug) in want {
            let cfg = flags(kind).resolve().unwrap();
            assert_eq!(cfg.augmentation(), aug, "--aug {kind}");
            assert_eq!(cfg.augmentation().kind(), kind);
            assert_eq!(
                cfg.sac.compute.precision,
                ConvPrecision::Bf16,
                "--conv-precision"
            );
        }
    }
}
