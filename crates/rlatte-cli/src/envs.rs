//! Building the environment stack of a run from its configuration: the DMC
//! task (rendering when the agent sees pixels), action repeat, and the area
//! resize from the render size to `env.image_size` (skipped with crop
//! augmentation, which crops in the agent). Frame stacking is the replay
//! buffer's job (it stores each frame once). Dreamer's stack renders its
//! 64×64 frames directly and repeats actions ([`dreamer`]).

use crate::config::dreamer::DreamerExperiment;
use crate::config::{EnvSection, ExperimentConfig};
use anyhow::{Context, Result};
use rlatte_envs::dmc::{DmcConfig, DmcEnv};
use rlatte_envs::wrappers::{ActionRepeat, Resize};
use rlatte_envs::Env;
use rlatte_sac::ObservationConfig;

/// The DMC task of `cfg`, rendering when the agent sees pixels or `render` is set.
pub fn dmc(cfg: &ExperimentConfig, render: bool) -> Result<DmcEnv> {
    let pixels = render || matches!(cfg.sac.observation, ObservationConfig::Pixels(_));
    dmc_of(&cfg.env, pixels)
}

/// The DMC task of an env section, rendering its frames when `pixels`.
pub fn dmc_of(env: &EnvSection, pixels: bool) -> Result<DmcEnv> {
    DmcEnv::new(&DmcConfig {
        task: env.task,
        models_dir: env.models_dir.clone(),
        render: pixels.then(|| env.render.clone()),
    })
    .with_context(|| {
        format!(
            "cannot create {} (run `cargo xtask setup` if MuJoCo or the DMC models are missing)",
            env.task
        )
    })
}

/// Dreamer's stack: the task rendering its 64×64 frames → action repeat.
pub fn dreamer(cfg: &DreamerExperiment) -> Result<Box<dyn Env>> {
    Ok(Box::new(ActionRepeat::new(
        dmc_of(&cfg.env, true)?,
        cfg.train.action_repeat as usize,
    )?))
}

/// The full stack a run trains and evaluates on: task → action repeat → resize.
pub fn build(cfg: &ExperimentConfig) -> Result<Box<dyn Env>> {
    build_with(cfg, false)
}

/// [`build`], rendering even for a state agent when `render` is set.
pub fn build_with(cfg: &ExperimentConfig, render: bool) -> Result<Box<dyn Env>> {
    let env = ActionRepeat::new(dmc(cfg, render)?, cfg.train.action_repeat as usize)?;
    let pixels = render || matches!(cfg.sac.observation, ObservationConfig::Pixels(_));
    let crop = matches!(cfg.augmentation(), rlatte_sac::Augmentation::Crop { .. });
    let (w, h, size) = (
        cfg.env.render.width,
        cfg.env.render.height,
        cfg.env.image_size,
    );
    if pixels && !crop && (w != size || h != size) {
        Ok(Box::new(Resize::new(env, size)?))
    } else {
        Ok(Box::new(env))
    }
}
