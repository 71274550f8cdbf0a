//! The experiment configuration: [`ExperimentConfig`] composes each crate's own
//! config type; [`compose`] layers it from the embedded `configs/base.ron`, the
//! task's file, the ablation's file, a `--config` overlay and flags, and
//! [`ExperimentConfig::validate`] rejects impossible values with the file, line
//! and column that set them.

pub mod layers;

use anyhow::Result;
use layers::{Layers, LocatedError};
use rlatte_envs::render::RenderConfig;
use rlatte_envs::task::Task;
use rlatte_sac::{Augmentation, ReplayConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `configs/base.ron`: Table 1's defaults.
pub const BASE_RON: &str = include_str!("../../../../configs/base.ron");

/// `configs/tasks/<task>.ron`, embedded, by task.
pub fn task_ron(task: Task) -> (&'static str, &'static str) {
    match task {
        Task::CartpoleSwingup => (
            "configs/tasks/cartpole_swingup.ron",
            include_str!("../../../../configs/tasks/cartpole_swingup.ron"),
        ),
        Task::WalkerWalk => (
            "configs/tasks/walker_walk.ron",
            include_str!("../../../../configs/tasks/walker_walk.ron"),
        ),
        Task::CheetahRun => (
            "configs/tasks/cheetah_run.ron",
            include_str!("../../../../configs/tasks/cheetah_run.ron"),
        ),
        Task::FingerSpin => (
            "configs/tasks/finger_spin.ron",
            include_str!("../../../../configs/tasks/finger_spin.ron"),
        ),
        Task::ReacherEasy => (
            "configs/tasks/reacher_easy.ron",
            include_str!("../../../../configs/tasks/reacher_easy.ron"),
        ),
        Task::BallInCupCatch => (
            "configs/tasks/ball_in_cup_catch.ron",
            include_str!("../../../../configs/tasks/ball_in_cup_catch.ron"),
        ),
        Task::HopperStand => (
            "configs/tasks/hopper_stand.ron",
            include_str!("../../../../configs/tasks/hopper_stand.ron"),
        ),
    }
}

/// Which observation and encoder an agent uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    /// R-LAtte attention encoder over stacked frames.
    #[default]
    Rlatte,
    /// SAC-AE / RAD convolutional encoder (SAC:Pixel).
    Pixel,
    /// No encoder: the task's state vector (SAC:State).
    State,
}

impl EncoderKind {
    /// Lower-case name used in run folder names.
    pub fn name(self) -> &'static str {
        match self {
            EncoderKind::Rlatte => "rlatte",
            EncoderKind::Pixel => "pixel",
            EncoderKind::State => "state",
        }
    }
}

/// What to run: task, observation/encoder, seed and budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSection {
    /// The DMC task.
    pub task: Task,
    /// Encoder (and so observation) kind.
    pub encoder: EncoderKind,
    /// Seed of everything random (environment resets, networks, replay sampling).
    pub seed: u64,
    /// Training budget in env steps (agent steps × action repeat).
    pub env_steps: u64,
}

impl Default for ExperimentSection {
    fn default() -> Self {
        Self {
            task: Task::CartpoleSwingup,
            encoder: EncoderKind::Rlatte,
            seed: 1,
            env_steps: 100_000,
        }
    }
}

/// How observations are produced from the task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// Env steps per agent step; rewards are summed (Table 1, per task).
    pub action_repeat: usize,
    /// Rendering (Table 1: 100×100 from camera 0).
    pub render: RenderConfig,
    /// Side of the frames the encoder sees (Table 1: 84). Without crop
    /// augmentation frames are area-resized to it; with crop they are stored at
    /// the render size and cropped to it.
    pub image_size: usize,
    /// Folder of the DMC models; `None` reads `$RLATTE_DMC_MODELS`.
    pub models_dir: Option<PathBuf>,
}

impl Default for EnvSection {
    fn default() -> Self {
        Self {
            action_repeat: 8,
            render: RenderConfig::default(),
            image_size: 84,
            models_dir: None,
        }
    }
}

/// What the runner logs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogSection {
    /// Write one `update` row to train.csv every this many updates.
    pub update_every: u64,
}

impl Default for LogSection {
    fn default() -> Self {
        Self { update_every: 100 }
    }
}

/// Everything one run needs; written to the run folder as `config.ron`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Task, encoder kind, seed, budget.
    pub experiment: ExperimentSection,
    /// Observation pipeline.
    pub env: EnvSection,
    /// Replay buffer (rlatte-sac).
    pub replay: ReplayConfig,
    /// Augmentation of sampled batches (rlatte-sac).
    pub augment: Augmentation,
    /// Logging.
    pub log: LogSection,
}

/// An impossible value: the dotted path of the field and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Invalid {
    /// Dotted path, e.g. `replay.capacity`.
    pub path: &'static str,
    /// What is wrong and what to do.
    pub message: String,
}

fn check(out: &mut Vec<Invalid>, ok: bool, path: &'static str, message: impl Into<String>) {
    if !ok {
        out.push(Invalid {
            path,
            message: message.into(),
        });
    }
}

impl ExperimentConfig {
    /// Values no run can use, each with the field that holds it.
    pub fn validate(&self) -> Vec<Invalid> {
        let mut v = Vec::new();
        check(&mut v, self.experiment.env_steps > 0, "experiment.env_steps", "must be at least 1");
        check(&mut v, self.env.action_repeat > 0, "env.action_repeat", "must be at least 1");
        check(&mut v, self.env.image_size > 0, "env.image_size", "must be at least 1");
        check(
            &mut v,
            self.env.render.width > 0 && self.env.render.height > 0,
            "env.render",
            "width and height must be at least 1",
        );
        check(&mut v, self.replay.capacity > 0, "replay.capacity", "must be at least 1");
        check(&mut v, self.replay.frame_stack > 0, "replay.frame_stack", "must be at least 1");
        if self.experiment.encoder != EncoderKind::State {
            let (w, h) = (self.env.render.width, self.env.render.height);
            match self.augment {
                Augmentation::Crop { size } => {
                    check(
                        &mut v,
                        size == self.env.image_size,
                        "augment",
                        format!(
                            "crop size {size} must equal env.image_size {}",
                            self.env.image_size
                        ),
                    );
                    check(
                        &mut v,
                        size <= w.min(h),
                        "augment",
                        format!("crop size {size} is larger than the {w}x{h} render"),
                    );
                }
                Augmentation::Shift { pad } => check(
                    &mut v,
                    pad < self.env.image_size,
                    "augment",
                    format!("shift pad {pad} must be below env.image_size"),
                ),
                Augmentation::None => {}
            }
        }
        v
    }

    /// Side of the frames stored in replay (render size with crop augmentation, else `image_size`).
    pub fn stored_size(&self) -> usize {
        match self.augment {
            Augmentation::Crop { .. } => self.env.render.width,
            _ => self.env.image_size,
        }
    }

    /// `<encoder>[-<variant>]`, as in run folder names.
    pub fn label(&self) -> String {
        self.experiment.encoder.name().to_string()
    }

    /// Pretty RON of the whole configuration.
    pub fn to_ron(&self) -> Result<String> {
        let pretty = ron::ser::PrettyConfig::new().struct_names(false);
        Ok(ron::ser::to_string_pretty(self, pretty)?)
    }
}

/// One layer of a composition: where it came from and its text.
#[derive(Debug, Clone)]
pub struct Source {
    /// Name used in error messages (a path or `command line (--flag)`).
    pub name: String,
    /// RON text.
    pub text: String,
}

/// Flag overrides, as dotted paths and RON values.
#[derive(Debug, Clone, Default)]
pub struct FlagOverrides {
    /// `(flag, path, ron value)` in the order given.
    pub items: Vec<(&'static str, &'static str, String)>,
}

impl FlagOverrides {
    /// Add one override.
    pub fn set(&mut self, flag: &'static str, path: &'static str, value: String) {
        self.items.push((flag, path, value));
    }
}

/// Configuration errors, each located.
#[derive(Debug, thiserror::Error)]
#[error("{}", .0.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("\n"))]
pub struct ConfigErrors(pub Vec<LocatedError>);

/// Layer `sources` in order, then validate.
pub fn compose_sources(sources: &[Source]) -> Result<(ExperimentConfig, Layers), ConfigErrors> {
    let mut it = sources.iter();
    let first = it.next().expect("at least the base layer");
    let mut layers = Layers::parse(&first.text, &first.name).map_err(|e| ConfigErrors(vec![e]))?;
    for s in it {
        layers.overlay(Layers::parse(&s.text, &s.name).map_err(|e| ConfigErrors(vec![e]))?);
    }
    finish(layers)
}

fn finish(layers: Layers) -> Result<(ExperimentConfig, Layers), ConfigErrors> {
    let cfg: ExperimentConfig = layers.deserialize().map_err(|e| ConfigErrors(vec![e]))?;
    let invalid = cfg.validate();
    if !invalid.is_empty() {
        return Err(ConfigErrors(
            invalid
                .into_iter()
                .map(|i| LocatedError {
                    origin: layers.origin_of(i.path).unwrap_or(layers::Origin {
                        file: "configs/base.ron".into(),
                        line: 1,
                        col: 1,
                    }),
                    message: format!("`{}` {}", i.path, i.message),
                })
                .collect(),
        ));
    }
    Ok((cfg, layers))
}

/// What a command line asks for.
#[derive(Debug, Clone, Default)]
pub struct Request {
    /// `--config FILE`.
    pub config_file: Option<PathBuf>,
    /// `--variant` (an ablation file name).
    pub variant: Option<String>,
    /// Flag overrides, applied last.
    pub flags: FlagOverrides,
}

/// Compose base ← task file ← ablation file ← `--config` ← flags.
///
/// The task is the one named by `--task`, else by the `--config` file, else the base's.
pub fn compose(req: &Request) -> Result<(ExperimentConfig, Layers), ConfigErrors> {
    let wrap = |e: LocatedError| ConfigErrors(vec![e]);
    let mut layers = Layers::parse(BASE_RON, "configs/base.ron").map_err(wrap)?;
    let user = match &req.config_file {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| {
                wrap(LocatedError {
                    origin: layers::Origin {
                        file: p.display().to_string().into(),
                        line: 1,
                        col: 1,
                    },
                    message: format!("cannot read the config file: {e}"),
                })
            })?;
            Some(Layers::parse(&text, &p.display().to_string()).map_err(wrap)?)
        }
        None => None,
    };
    let flag_layers = req
        .flags
        .items
        .iter()
        .map(|(flag, path, value)| Layers::from_flag(path, value, flag))
        .collect::<Result<Vec<_>, _>>()
        .map_err(wrap)?;
    // Which task's file to take: the last layer that names one.
    let mut probe = layers.clone();
    if let Some(u) = &user {
        probe.overlay(u.clone());
    }
    for f in &flag_layers {
        probe.overlay(f.clone());
    }
    let task: Task = match probe.leaf_text("experiment.task") {
        Some(t) => t.parse().map_err(|e| {
            wrap(LocatedError {
                origin: probe.origin_of("experiment.task").expect("set"),
                message: format!("{e}"),
            })
        })?,
        None => Task::CartpoleSwingup,
    };
    let (name, text) = task_ron(task);
    layers.overlay(Layers::parse(text, name).map_err(wrap)?);
    if let Some(v) = &req.variant {
        let (name, text) = ablation_ron(v).ok_or_else(|| {
            wrap(LocatedError {
                origin: layers::Origin {
                    file: "command line (--variant)".into(),
                    line: 1,
                    col: 1,
                },
                message: format!(
                    "unknown variant `{v}`; known: full, {}",
                    ABLATIONS.iter().map(|a| a.0).collect::<Vec<_>>().join(", ")
                ),
            })
        })?;
        layers.overlay(Layers::parse(text, name).map_err(wrap)?);
    }
    if let Some(u) = user {
        layers.overlay(u);
    }
    for f in flag_layers {
        layers.overlay(f);
    }
    finish(layers)
}

/// The ablation variants with their embedded files `configs/ablations/<variant>.ron`.
pub const ABLATIONS: [(&str, &str, &str); 5] = [
    (
        "stack-then-encode",
        "configs/ablations/stack-then-encode.ron",
        include_str!("../../../../configs/ablations/stack-then-encode.ron"),
    ),
    (
        "hadamard-before",
        "configs/ablations/hadamard-before.ron",
        include_str!("../../../../configs/ablations/hadamard-before.ron"),
    ),
    (
        "hadamard-after",
        "configs/ablations/hadamard-after.ron",
        include_str!("../../../../configs/ablations/hadamard-after.ron"),
    ),
    (
        "add",
        "configs/ablations/add.ron",
        include_str!("../../../../configs/ablations/add.ron"),
    ),
    (
        "concat",
        "configs/ablations/concat.ron",
        include_str!("../../../../configs/ablations/concat.ron"),
    ),
];

/// The embedded file of an ablation variant (`full` has none).
pub fn ablation_ron(variant: &str) -> Option<(&'static str, &'static str)> {
    ABLATIONS
        .iter()
        .find(|a| a.0 == variant)
        .map(|a| (a.1, a.2))
}

/// Load a run folder's `config.ron` (no overlays).
pub fn load_run_config(path: &Path) -> Result<ExperimentConfig, ConfigErrors> {
    let wrap = |e: LocatedError| ConfigErrors(vec![e]);
    let text = std::fs::read_to_string(path).map_err(|e| {
        wrap(LocatedError {
            origin: layers::Origin {
                file: path.display().to_string().into(),
                line: 1,
                col: 1,
            },
            message: format!("cannot read: {e}"),
        })
    })?;
    let layers = Layers::parse(&text, &path.display().to_string()).map_err(wrap)?;
    finish(layers).map(|(c, _)| c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_embedded_file_composes() {
        for t in Task::ALL {
            let mut req = Request::default();
            req.flags.set("--task", "experiment.task", t.name().into());
            let (cfg, _) = compose(&req).unwrap_or_else(|e| panic!("{t}: {e}"));
            assert_eq!(cfg.experiment.task, t);
        }
        for (v, _, _) in ABLATIONS {
            let req = Request {
                variant: Some(v.into()),
                ..Request::default()
            };
            compose(&req).unwrap_or_else(|e| panic!("{v}: {e}"));
        }
    }

    #[test]
    fn table_one_values_per_task() {
        let get = |t: Task| {
            let mut req = Request::default();
            req.flags.set("--task", "experiment.task", t.name().into());
            compose(&req).unwrap().0
        };
        assert_eq!(get(Task::CartpoleSwingup).env.action_repeat, 8);
        assert_eq!(get(Task::WalkerWalk).env.action_repeat, 2);
        assert_eq!(get(Task::FingerSpin).env.action_repeat, 2);
        assert_eq!(get(Task::CheetahRun).env.action_repeat, 4);
        assert_eq!(get(Task::ReacherEasy).env.action_repeat, 4);
    }

    #[test]
    fn flags_beat_config_files_and_impossible_values_are_located() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("over.ron");
        std::fs::write(&p, "(\n  replay: (capacity: 0),\n  experiment: (seed: 5),\n)\n").unwrap();
        let mut req = Request {
            config_file: Some(p.clone()),
            ..Request::default()
        };
        let e = compose(&req).unwrap_err().to_string();
        assert!(e.contains(&format!("{}:2:12", p.display())), "{e}");
        assert!(e.contains("replay.capacity"), "{e}");
        std::fs::write(&p, "(experiment: (seed: 5))").unwrap();
        req.flags.set("--seed", "experiment.seed", "9".into());
        assert_eq!(compose(&req).unwrap().0.experiment.seed, 9);
    }
}
