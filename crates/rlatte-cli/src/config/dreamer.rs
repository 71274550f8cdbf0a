//! The configuration of a Dreamer run ([`DreamerExperiment`]): the task and
//! its rendering (the CLI's [`EnvSection`]), rlatte-dreamer's own
//! [`DreamerConfig`] and [`DreamerTrainConfig`], and logging. [`compose`]
//! layers the embedded `configs/agents/dreamer.ron`, a `--config` overlay and
//! flags; errors carry the file, line and column that set the value.

use std::path::Path;

use anyhow::Result;
use rlatte_dreamer::{DreamerConfig, DreamerTrainConfig};
use serde::{Deserialize, Serialize};

use super::layers::{read_config_file, Layers, LocatedError, Origin};
use super::{ConfigErrors, EnvSection, LogSection, Request};

/// `configs/agents/dreamer.ron`.
pub const DREAMER_RON: &str = include_str!("../../../../configs/agents/dreamer.ron");
const DREAMER_FILE: &str = "configs/agents/dreamer.ron";

/// Everything one Dreamer run needs; written to the run folder as `config.ron`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DreamerExperiment {
    /// Task and rendering (64×64 frames, no resize).
    pub env: EnvSection,
    /// Networks, losses, imagination, optimisers (rlatte-dreamer).
    #[serde(default)]
    pub dreamer: DreamerConfig,
    /// Replay, schedule, evaluation, checkpoints, seed (rlatte-dreamer).
    #[serde(default)]
    pub train: DreamerTrainConfig,
    /// Logging.
    pub log: LogSection,
}

impl DreamerExperiment {
    /// The label in run-folder names.
    pub fn label(&self) -> &'static str {
        "dreamer"
    }

    /// Pretty RON, as written to `config.ron`.
    pub fn to_ron(&self) -> Result<String> {
        let pretty = ron::ser::PrettyConfig::new().struct_names(false);
        Ok(ron::ser::to_string_pretty(self, pretty)?)
    }

    /// An error naming the first impossible value, if any (for a
    /// configuration read back from a file, e.g. a Slurm grid's cell).
    pub fn validate_or_bail(&self) -> anyhow::Result<()> {
        match self.invalid() {
            None => Ok(()),
            Some((path, message)) => {
                anyhow::bail!("invalid configuration:\n`{path}` {message}")
            }
        }
    }

    /// The first impossible value, as `(dotted path, message)`: the library
    /// configs' own checks, then the frames' size against the networks'.
    fn invalid(&self) -> Option<(String, String)> {
        let from_lib = |section: &str, e: rlatte_dreamer::DreamerError| {
            // the library names the field in backticks: "`horizon` must ..."
            let msg = e.to_string();
            let field = msg.split('`').nth(1).unwrap_or("").to_string();
            (format!("{section}.{field}"), msg)
        };
        if let Err(e) = self.dreamer.validate() {
            return Some(from_lib("dreamer", e));
        }
        if let Err(e) = self.train.validate() {
            return Some(from_lib("train", e));
        }
        let size = self.dreamer.image_size;
        if self.env.image_size != size {
            return Some((
                "env.image_size".into(),
                format!("Dreamer's networks take {size}x{size} frames: set image_size: {size}"),
            ));
        }
        if self.env.render.width != size || self.env.render.height != size {
            return Some((
                "env.render".into(),
                format!("Dreamer renders its {size}x{size} frames directly: set width and height to {size}"),
            ));
        }
        None
    }
}

fn finish(layers: Layers) -> Result<DreamerExperiment, ConfigErrors> {
    let cfg: DreamerExperiment = layers.deserialize().map_err(|e| ConfigErrors(vec![e]))?;
    if let Some((path, message)) = cfg.invalid() {
        // the innermost field some layer set, else the section, else the file
        let mut origin = None;
        let mut p = path.as_str();
        loop {
            if let Some(o) = layers.origin_of(p) {
                origin = Some(o);
                break;
            }
            match p.rfind('.') {
                Some(i) => p = &p[..i],
                None => break,
            }
        }
        return Err(ConfigErrors(vec![LocatedError {
            origin: origin.unwrap_or(Origin {
                file: DREAMER_FILE.into(),
                line: 1,
                col: 1,
            }),
            message: format!("`{path}`: {message}"),
        }]));
    }
    Ok(cfg)
}

/// Compose `configs/agents/dreamer.ron` ← `--config` ← flags (`--task`,
/// `--seed`, `--env-steps`).
pub fn compose(req: &Request) -> Result<DreamerExperiment, ConfigErrors> {
    let wrap = |e: LocatedError| ConfigErrors(vec![e]);
    let mut layers = Layers::parse(DREAMER_RON, DREAMER_FILE).map_err(wrap)?;
    if let Some(p) = &req.config_file {
        let text = read_config_file(p).map_err(wrap)?;
        layers.overlay(Layers::parse(&text, &p.display().to_string()).map_err(wrap)?);
    }
    for (flag, path, value) in &req.flags.items {
        // SAC's loop section names the budget differently.
        let path = match *path {
            "train.total_env_steps" => "train.env_steps",
            p => p,
        };
        layers.overlay(Layers::from_flag(path, value, flag).map_err(wrap)?);
    }
    finish(layers)
}

/// Whether the run folder's `config.ron` at `path` is a Dreamer run's.
pub fn is_dreamer_run(path: &Path) -> bool {
    read_config_file(path)
        .ok()
        .and_then(|t| Layers::parse(&t, "config.ron").ok())
        .is_some_and(|l| l.origin_of("dreamer").is_some())
}

/// Load a Dreamer run folder's `config.ron`.
pub fn load_run_config(path: &Path) -> Result<DreamerExperiment, ConfigErrors> {
    let wrap = |e: LocatedError| ConfigErrors(vec![e]);
    let text = read_config_file(path).map_err(wrap)?;
    finish(Layers::parse(&text, &path.display().to_string()).map_err(wrap)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_file_gives_dreamers_defaults_and_flags_override_it() {
        let cfg = compose(&Request::default()).unwrap();
        assert_eq!(cfg.dreamer, DreamerConfig::default());
        assert_eq!(cfg.train, DreamerTrainConfig::default());
        assert_eq!((cfg.env.render.width, cfg.env.image_size), (64, 64));
        let mut req = Request::default();
        req.flags.set("--task", "env.task", "walker_walk".into());
        req.flags.set("--seed", "train.seed", "3".into());
        req.flags
            .set("--env-steps", "train.total_env_steps", "2000".into());
        let cfg = compose(&req).unwrap();
        assert_eq!(cfg.env.task, rlatte_envs::task::Task::WalkerWalk);
        assert_eq!((cfg.train.seed, cfg.train.env_steps), (3, 2000));
        // the written config reads back as a Dreamer run
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("config.ron");
        std::fs::write(&p, cfg.to_ron().unwrap()).unwrap();
        assert!(is_dreamer_run(&p));
        assert_eq!(load_run_config(&p).unwrap(), cfg);
    }

    #[test]
    fn bad_values_are_located_in_the_overlay_that_set_them() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("over.ron");
        std::fs::write(&p, "(\n  dreamer: (\n    lambda: 1.5,\n  ),\n)\n").unwrap();
        let req = Request {
            config_file: Some(p.clone()),
            ..Request::default()
        };
        let e = compose(&req).unwrap_err().to_string();
        assert!(e.contains("over.ron:3:"), "{e}");
        assert!(e.contains("dreamer.lambda"), "{e}");
        std::fs::write(&p, "(env: (image_size: 84))").unwrap();
        let e = compose(&req).unwrap_err().to_string();
        assert!(
            e.contains("over.ron:1:") && e.contains("env.image_size"),
            "{e}"
        );
        std::fs::write(&p, "(dreamer: (nope: 1))").unwrap();
        assert!(compose(&req).is_err());
    }
}
