//! The experiment configuration: [`ExperimentConfig`] composes each crate's own
//! config type; [`compose`] layers it from the embedded `configs/base.ron`, the
//! task's file, the agent's file (`--agent`), a `--config` overlay and flags
//! (`--variant` among them), and
//! [`ExperimentConfig::validate`] rejects impossible values with the file, line
//! and column that set them.

pub mod dreamer;
pub mod layers;

use anyhow::Result;
use layers::{read_config_file, Layers, LocatedError};
use rlatte_encoder::{EncoderConfig, Variant};
use rlatte_envs::render::RenderConfig;
use rlatte_envs::task::Task;
use rlatte_sac::config::{ObservationConfig, SacConfig, TrainConfig};
use rlatte_sac::Augmentation;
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

/// A whole agent, as `--agent` selects it: a layer over the base and task
/// configuration (after the task's file, before `--config` and flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum AgentKind {
    /// SAC as the paper runs it (configs/base.ron; the encoder from `--encoder`).
    #[default]
    Sac,
    /// DrQ: SAC-AE encoder, random shifts, K = 2 target and M = 2 critic copies
    /// (configs/agents/drq.ron).
    Drq,
    /// Dreamer, the model-based baseline (rlatte-dreamer): its own
    /// configuration (configs/agents/dreamer.ron, [`dreamer::DreamerExperiment`]),
    /// not a layer over SAC's.
    Dreamer,
}

impl AgentKind {
    /// Lower-case name (as on the command line).
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::Sac => "sac",
            AgentKind::Drq => "drq",
            AgentKind::Dreamer => "dreamer",
        }
    }

    /// The embedded layer of this agent over SAC's base (`sac` has none: it
    /// is the base; `dreamer` has none: it is not a SAC agent).
    pub fn layer_ron(self) -> Option<(&'static str, &'static str)> {
        match self {
            AgentKind::Sac | AgentKind::Dreamer => None,
            AgentKind::Drq => Some((
                "configs/agents/drq.ron",
                include_str!("../../../../configs/agents/drq.ron"),
            )),
        }
    }
}

/// Which observation and encoder an agent uses (derived from `sac.observation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EncoderKind {
    /// R-LAtte attention encoder over stacked frames.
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

    /// The `sac.observation` a `--encoder` flag sets (paper defaults of that
    /// encoder; the augmentation is kept by the overlay).
    pub fn observation_ron(self) -> &'static str {
        match self {
            EncoderKind::Rlatte => "Pixels((encoder: RLatte((frame_filters: 10, num_filters: 32, num_layers: 3, feature_dim: 50, tanh: false, variant: Full)), augmentation: None))",
            EncoderKind::Pixel => "Pixels((encoder: Pixel((num_filters: 32, num_layers: 4, feature_dim: 50, tanh: false)), augmentation: None))",
            EncoderKind::State => "State",
        }
    }
}

/// The task and how its observations are produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// The DMC task.
    pub task: Task,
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
            task: Task::CartpoleSwingup,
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
    /// Write one `update` row to train.csv (and to TensorBoard) every this many updates.
    pub update_every: u64,
    /// Also write TensorBoard event files into `<run>/tensorboard/` (absent
    /// in run folders written before it existed: then on).
    #[serde(default = "yes")]
    pub tensorboard: bool,
}

fn yes() -> bool {
    true
}

impl Default for LogSection {
    fn default() -> Self {
        Self {
            update_every: 100,
            tensorboard: true,
        }
    }
}

/// Where a `config.ron` written before `sac.compute` existed kept the
/// convolutions' precision (`compute: (conv_precision: Bf16)` at the top
/// level). Read only: [`ExperimentConfig`]'s loaders move it into
/// `sac.compute.precision`, and it is never written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LegacyComputeSection {
    /// The precision those runs trained with.
    pub conv_precision: rlatte_nn::kernels::ConvPrecision,
}

/// Everything one run needs; written to the run folder as `config.ron`.
///
/// Each section is the owning crate's own type: the CLI only composes them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Task and observation pipeline.
    pub env: EnvSection,
    /// The agent: observation (encoder, augmentation), networks, optimisers (rlatte-sac).
    pub sac: SacConfig,
    /// The training loop: seed, budget, action repeat, evaluation, checkpoints, replay (rlatte-sac).
    pub train: TrainConfig,
    /// Logging.
    pub log: LogSection,
    /// The old home of the convolutions' precision, read from run folders
    /// written before `sac.compute` existed and moved there on load (see
    /// [`LegacyComputeSection`]); always `None` after loading, never written.
    #[serde(
        default,
        rename = "compute",
        skip_serializing,
        deserialize_with = "present"
    )]
    pub legacy_compute: Option<LegacyComputeSection>,
}

/// An optional field written without `Some(…)` (as the old files have it).
fn present<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<LegacyComputeSection>, D::Error> {
    LegacyComputeSection::deserialize(d).map(Some)
}

/// An impossible value: the dotted path of the field and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Invalid {
    /// Dotted path, e.g. `sac.batch_size`.
    pub path: String,
    /// What is wrong and what to do.
    pub message: String,
}

fn check(out: &mut Vec<Invalid>, ok: bool, path: &str, message: impl Into<String>) {
    if !ok {
        out.push(Invalid {
            path: path.to_string(),
            message: message.into(),
        });
    }
}

/// Largest render width or height (a frame is allocated per step).
pub const MAX_RENDER_SIDE: usize = 4096;

impl ExperimentConfig {
    /// Values no run can use, each with the field that holds it: the
    /// library configs' own rules ([`SacConfig::issues`](rlatte_sac::SacConfig::issues),
    /// [`TrainConfig::issues`](rlatte_sac::TrainConfig::issues)) under their
    /// section, then what only a whole experiment can check (the render
    /// against the image size and the augmentation, logging).
    pub fn validate(&self) -> Vec<Invalid> {
        let mut v: Vec<Invalid> = self
            .sac
            .issues()
            .into_iter()
            .map(|i| i.within("sac"))
            .chain(self.train.issues().into_iter().map(|i| i.within("train")))
            .map(|i| Invalid {
                path: i.field,
                message: i.message,
            })
            .collect();
        check(
            &mut v,
            self.log.update_every > 0,
            "log.update_every",
            "must be at least 1",
        );
        if let ObservationConfig::Pixels(px) = &self.sac.observation {
            let (w, h) = (self.env.render.width, self.env.render.height);
            check(
                &mut v,
                w > 0 && h > 0,
                "env.render",
                "width and height must be at least 1",
            );
            check(
                &mut v,
                self.env.image_size > 0,
                "env.image_size",
                "must be at least 1",
            );
            check(
                &mut v,
                self.env.image_size <= w.min(h),
                "env.image_size",
                format!("{} is larger than the {w}x{h} render", self.env.image_size),
            );
            match px.augmentation {
                Augmentation::Crop { size } => check(
                    &mut v,
                    size == self.env.image_size,
                    "sac.observation.augmentation",
                    format!(
                        "crop size {size} must equal env.image_size {}",
                        self.env.image_size
                    ),
                ),
                Augmentation::Shift { pad } => check(
                    &mut v,
                    pad < self.env.image_size,
                    "sac.observation.augmentation",
                    format!("shift pad {pad} must be below env.image_size"),
                ),
                Augmentation::None => {}
            }
        }
        let (w, h) = (self.env.render.width, self.env.render.height);
        check(
            &mut v,
            w <= MAX_RENDER_SIDE && h <= MAX_RENDER_SIDE,
            "env.render",
            format!("width and height must be at most {MAX_RENDER_SIDE}, got {w}x{h}"),
        );
        v
    }

    /// [`ExperimentConfig::validate`] as an error listing every problem (no positions).
    pub fn validate_or_bail(&self) -> Result<()> {
        let v = self.validate();
        if v.is_empty() {
            return Ok(());
        }
        let lines: Vec<String> = v
            .iter()
            .map(|i| format!("`{}` {}", i.path, i.message))
            .collect();
        anyhow::bail!("invalid configuration:\n{}", lines.join("\n"))
    }

    /// Which encoder kind the observation config selects.
    pub fn encoder_kind(&self) -> EncoderKind {
        match &self.sac.observation {
            ObservationConfig::State => EncoderKind::State,
            ObservationConfig::Pixels(px) => match px.encoder {
                EncoderConfig::Pixel(_) => EncoderKind::Pixel,
                EncoderConfig::RLatte(_) => EncoderKind::Rlatte,
            },
        }
    }

    /// The R-LAtte variant, for R-LAtte agents.
    pub fn variant(&self) -> Option<Variant> {
        match &self.sac.observation {
            ObservationConfig::Pixels(px) => match px.encoder {
                EncoderConfig::RLatte(c) => Some(c.variant),
                EncoderConfig::Pixel(_) => None,
            },
            ObservationConfig::State => None,
        }
    }

    /// The augmentation (none for state agents).
    pub fn augmentation(&self) -> Augmentation {
        match &self.sac.observation {
            ObservationConfig::Pixels(px) => px.augmentation,
            ObservationConfig::State => Augmentation::None,
        }
    }

    /// Side of the frames stored in replay (render size with crop augmentation, else `image_size`).
    pub fn stored_size(&self) -> usize {
        match self.augmentation() {
            Augmentation::Crop { .. } => self.env.render.width,
            _ => self.env.image_size,
        }
    }

    /// `<encoder>[-<variant>][-crop|-shift][-k<K>m<M>][-bf16]`, as in run folder
    /// names and plot legends (`rlatte`, `rlatte-concat`, `pixel`, `pixel-crop`,
    /// `pixel-crop-bf16`, `state`); DrQ (SAC-AE encoder, shifts, K = M = 2) is
    /// `drq`. Pixel runs with the experimental bf16 convs get their own curve
    /// (state runs have no convs, so no suffix).
    pub fn label(&self) -> String {
        let base = match self.variant() {
            Some(Variant::Full) | None => self.encoder_kind().name().to_string(),
            Some(v) => format!("rlatte-{v}"),
        };
        let copies = self.sac.copies;
        let drq = rlatte_sac::config::AugmentedCopies::DRQ;
        let base = match self.augmentation() {
            // DrQ exactly: SAC-AE encoder, shifts, K = M = 2
            Augmentation::Shift { .. }
                if copies == drq && self.encoder_kind() == EncoderKind::Pixel =>
            {
                "drq".to_string()
            }
            Augmentation::None => base,
            Augmentation::Crop { .. } => format!("{base}-crop"),
            Augmentation::Shift { .. } => format!("{base}-shift"),
        };
        let base = if copies.is_single() || base == "drq" {
            base
        } else {
            format!("{base}-k{}m{}", copies.target, copies.critic)
        };
        match (self.sac.compute.precision, self.encoder_kind()) {
            // a state agent has no convolutions: the precision changes nothing
            (rlatte_nn::kernels::ConvPrecision::F32, _) | (_, EncoderKind::State) => base,
            (rlatte_nn::kernels::ConvPrecision::Bf16, _) => format!("{base}-bf16"),
        }
    }

    /// Move an old top-level `compute: (conv_precision: …)` into
    /// `sac.compute.precision`. Where both are given and disagree, the
    /// problem, at the old field.
    fn migrate_legacy_compute(&mut self) -> Vec<Invalid> {
        let Some(old) = self.legacy_compute.take() else {
            return Vec::new();
        };
        let default = rlatte_nn::kernels::ConvPrecision::default();
        let new = self.sac.compute.precision;
        if new != default && new != old.conv_precision {
            return vec![Invalid {
                path: "compute.conv_precision".into(),
                message: format!(
                    "says {} but sac.compute.precision says {new}; keep only \
                     sac.compute.precision (the old top-level `compute` section is \
                     read only from run folders written before it moved)",
                    old.conv_precision
                ),
            }];
        }
        self.sac.compute.precision = old.conv_precision;
        Vec::new()
    }

    /// Pretty RON of the whole configuration.
    pub fn to_ron(&self) -> Result<String> {
        let pretty = ron::ser::PrettyConfig::new().struct_names(false);
        Ok(ron::ser::to_string_pretty(self, pretty)?)
    }
}

/// The `--aug crop` value: `IMAGE_SIZE` is replaced by the layered `env.image_size`.
pub const CROP_TO_IMAGE_SIZE: &str = "Crop(size: IMAGE_SIZE)";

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

fn finish(layers: Layers) -> Result<(ExperimentConfig, Layers), ConfigErrors> {
    let mut cfg: ExperimentConfig = layers.deserialize().map_err(|e| ConfigErrors(vec![e]))?;
    let mut invalid = cfg.migrate_legacy_compute();
    invalid.extend(cfg.validate());
    if !invalid.is_empty() {
        return Err(ConfigErrors(
            invalid
                .into_iter()
                .map(|i| LocatedError {
                    origin: layers.origin_of(&i.path).unwrap_or(layers::Origin {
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
    /// `--encoder`: applied after `--config`, keeping its encoder settings when of this kind.
    pub encoder: Option<EncoderKind>,
    /// `--agent`: its layer goes right after the task's file.
    pub agent: Option<AgentKind>,
    /// Flag overrides, applied last.
    pub flags: FlagOverrides,
}

/// Compose base ← task file ← agent file ← `--config` ← `--encoder` ← flags.
///
/// The task is the one named by `--task`, else by the `--config` file, else the base's.
pub fn compose(req: &Request) -> Result<(ExperimentConfig, Layers), ConfigErrors> {
    let wrap = |e: LocatedError| ConfigErrors(vec![e]);
    if req.agent == Some(AgentKind::Dreamer) {
        return Err(wrap(LocatedError {
            origin: layers::Origin {
                file: "command line (--agent)".into(),
                line: 1,
                col: 1,
            },
            message: "Dreamer is not a SAC agent: its runs are composed by `dreamer::compose` \
                      (`rlatte train --agent dreamer`)"
                .into(),
        }));
    }
    let mut layers = Layers::parse(BASE_RON, "configs/base.ron").map_err(wrap)?;
    let user = match &req.config_file {
        Some(p) => {
            let text = read_config_file(p).map_err(wrap)?;
            Some(Layers::parse(&text, &p.display().to_string()).map_err(wrap)?)
        }
        None => None,
    };
    let mut sized = layers.clone();
    if let Some(u) = &user {
        sized.overlay(u.clone());
    }
    let image_size = sized
        .leaf_text("env.image_size")
        .unwrap_or_else(|| "84".into());
    let flag_layers = req
        .flags
        .items
        .iter()
        .map(|(flag, path, value)| {
            Layers::from_flag(path, &value.replace("IMAGE_SIZE", &image_size), flag)
        })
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
    let task: Task = match probe.leaf_text("env.task") {
        Some(t) => t.parse().map_err(|e| {
            wrap(LocatedError {
                origin: probe.origin_of("env.task").expect("set"),
                message: format!("{e}"),
            })
        })?,
        None => Task::CartpoleSwingup,
    };
    let (name, text) = task_ron(task);
    layers.overlay(Layers::parse(text, name).map_err(wrap)?);
    if let Some((name, text)) = req.agent.and_then(AgentKind::layer_ron) {
        layers.overlay(Layers::parse(text, name).map_err(wrap)?);
    }
    if let Some(u) = user {
        layers.overlay(u);
    }
    if let Some(kind) = req.encoder {
        // Keep the layered encoder settings (e.g. a small test network) when
        // they already are of the asked kind; otherwise take its defaults.
        let same = match kind {
            EncoderKind::State => layers.name_at("sac.observation").as_deref() == Some("State"),
            EncoderKind::Rlatte | EncoderKind::Pixel => {
                layers.name_at("sac.observation").as_deref() == Some("Pixels")
                    && layers.name_at("sac.observation.encoder").as_deref()
                        == Some(if kind == EncoderKind::Pixel {
                            "Pixel"
                        } else {
                            "RLatte"
                        })
            }
        };
        if !same {
            layers.overlay(
                Layers::from_flag("sac.observation", kind.observation_ron(), "--encoder")
                    .map_err(wrap)?,
            );
        }
    }
    for f in flag_layers {
        layers.overlay(f);
    }
    finish(layers)
}

/// What `plot` needs of any run folder's `config.ron`, SAC's or Dreamer's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunIdentity {
    /// The task.
    pub task: Task,
    /// The agent's label (as in run-folder names).
    pub label: String,
    /// The seed.
    pub seed: u64,
}

/// Read the task, label and seed of the run whose `config.ron` is `path`.
pub fn run_identity(path: &Path) -> Result<RunIdentity, ConfigErrors> {
    if dreamer::is_dreamer_run(path) {
        let c = dreamer::load_run_config(path)?;
        return Ok(RunIdentity {
            task: c.env.task,
            label: c.label().to_string(),
            seed: c.train.seed,
        });
    }
    let c = load_run_config(path)?;
    Ok(RunIdentity {
        task: c.env.task,
        label: c.label(),
        seed: c.train.seed,
    })
}

/// Load a run folder's `config.ron` (no overlays).
pub fn load_run_config(path: &Path) -> Result<ExperimentConfig, ConfigErrors> {
    let wrap = |e: LocatedError| ConfigErrors(vec![e]);
    let text = read_config_file(path).map_err(wrap)?;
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
            req.flags.set("--task", "env.task", t.name().into());
            let (cfg, _) = compose(&req).unwrap_or_else(|e| panic!("{t}: {e}"));
            assert_eq!(cfg.env.task, t);
        }
        for v in Variant::ALL {
            let mut req = Request::default();
            req.flags.set(
                "--variant",
                "sac.observation.encoder.variant",
                ron::to_string(&v).unwrap(),
            );
            let (cfg, _) = compose(&req).unwrap_or_else(|e| panic!("{v}: {e}"));
            assert_eq!(cfg.variant(), Some(v));
        }
    }

    #[test]
    fn the_drq_layer_is_rlatte_sacs_drq_preset_on_every_task() {
        for t in Task::ALL {
            let mut req = Request {
                agent: Some(AgentKind::Drq),
                ..Request::default()
            };
            req.flags.set("--task", "env.task", t.name().into());
            let (cfg, _) = compose(&req).unwrap_or_else(|e| panic!("{t}: {e}"));
            assert_eq!(cfg.sac, SacConfig::drq(), "{t}");
            assert_eq!(cfg.label(), "drq");
            assert_eq!((cfg.env.render.width, cfg.env.render.height), (84, 84));
            // the task's action repeat (PlaNet's, as DrQ uses) is kept
            let (_, task_text) = task_ron(t);
            let plain = compose(&{
                let mut r = Request::default();
                r.flags.set("--task", "env.task", t.name().into());
                r
            })
            .unwrap()
            .0;
            assert_eq!(
                cfg.train.action_repeat, plain.train.action_repeat,
                "{task_text}"
            );
        }
    }

    #[test]
    fn table_one_values_per_task() {
        let get = |t: Task| {
            let mut req = Request::default();
            req.flags.set("--task", "env.task", t.name().into());
            compose(&req).unwrap().0
        };
        let c = get(Task::CartpoleSwingup);
        assert_eq!(
            (c.train.action_repeat, c.train.eval_every_agent_steps),
            (8, 2500)
        );
        let w = get(Task::WalkerWalk);
        assert_eq!(
            (w.train.action_repeat, w.train.eval_every_agent_steps),
            (2, 1000)
        );
        assert_eq!(get(Task::FingerSpin).train.action_repeat, 2);
        let h = get(Task::CheetahRun);
        assert_eq!(h.train.action_repeat, 4);
        assert_eq!(
            (h.sac.critic_optimizer.lr, h.sac.actor_optimizer.lr),
            (2e-4, 2e-4)
        );
        assert_eq!(c.sac.critic_optimizer.lr, 1e-3);
        assert_eq!(get(Task::ReacherEasy).train.action_repeat, 4);
        // The default run: R-LAtte, no augmentation, Table 1's SAC constants.
        assert_eq!(c.label(), "rlatte");
        assert_eq!(c.sac.batch_size, 128);
        assert_eq!(c.sac.alpha_optimizer.lr, 1e-4);
        assert_eq!(c.train.replay.capacity, 100_000);
    }

    /// Every campaign overlay composes with its task (named by the file,
    /// `<task>_100k.ron`) into a 100k-env-step run that evaluates and
    /// checkpoints every 5,000 env steps; Dreamer's (`dreamer_100k.ron`, any
    /// task) into a 100k run that evaluates every 5,000 env steps and
    /// checkpoints after every round of training.
    #[test]
    fn campaign_overlays_compose_with_their_tasks() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/campaigns");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let p = e.path();
            let name = p.file_stem().unwrap().to_string_lossy().into_owned();
            if name == "dreamer_100k" {
                for task in Task::ALL {
                    let mut req = Request {
                        config_file: Some(p.clone()),
                        agent: Some(AgentKind::Dreamer),
                        ..Request::default()
                    };
                    req.flags.set("--task", "env.task", task.name().into());
                    let c =
                        dreamer::compose(&req).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                    let t = &c.train;
                    assert_eq!(c.env.task, task);
                    assert_eq!(t.env_steps, 100_000);
                    assert_eq!(t.eval_every_env_steps, 5_000);
                    assert_eq!(t.checkpoint_every_env_steps, t.train_every_env_steps);
                }
                continue;
            }
            let task = name.strip_suffix("_100k").expect("<task>_100k.ron");
            let mut req = Request {
                config_file: Some(p.clone()),
                ..Request::default()
            };
            req.flags.set("--task", "env.task", task.into());
            let c = compose(&req)
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
                .0;
            let t = &c.train;
            assert_eq!(c.env.task.name(), task);
            assert_eq!(t.total_env_steps, 100_000, "{name}");
            assert_eq!(t.eval_every_agent_steps * t.action_repeat, 5_000, "{name}");
            assert_eq!(
                t.checkpoint_every_agent_steps,
                Some(t.eval_every_agent_steps),
                "{name}"
            );
            n += 1;
        }
        assert!(
            n >= 2,
            "cartpole and ball_in_cup overlays expected, found {n}"
        );
    }

    #[test]
    fn flags_beat_config_files_and_impossible_values_are_located() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("over.ron");
        std::fs::write(&p, "(\n  sac: (batch_size: 0),\n  train: (seed: 5),\n)\n").unwrap();
        let mut req = Request {
            config_file: Some(p.clone()),
            ..Request::default()
        };
        let e = compose(&req).unwrap_err().to_string();
        assert!(e.contains(&format!("{}:2:9", p.display())), "{e}");
        assert!(e.contains("sac.batch_size"), "{e}");
        std::fs::write(&p, "(train: (seed: 5))").unwrap();
        req.flags.set("--seed", "train.seed", "9".into());
        assert_eq!(compose(&req).unwrap().0.train.seed, 9);
    }

    #[test]
    fn conv_precision_defaults_to_f32_and_old_run_configs_still_load() {
        use rlatte_nn::kernels::{Compute, ConvPrecision};
        let c = compose(&Request::default()).unwrap().0;
        assert_eq!(c.sac.compute, Compute::F32);
        let mut req = Request::default();
        req.flags
            .set("--conv-precision", "sac.compute.precision", "Bf16".into());
        let b = compose(&req).unwrap().0;
        assert_eq!(b.sac.compute, Compute::BF16);
        assert_eq!(c.label(), "rlatte");
        assert_eq!(b.label(), "rlatte-bf16", "bf16 runs get their own curve");
        let text = c.to_ron().unwrap();
        assert!(
            !text.contains("conv_precision"),
            "the old field is never written"
        );
        // a config.ron written before `compute` existed at all: fp32
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("config.ron");
        let start = text.find("compute:").expect("sac.compute written");
        let end = start + text[start..].find(')').unwrap() + 2;
        let without = format!("{}{}", &text[..start], &text[end..]);
        std::fs::write(&p, &without).unwrap();
        let old = load_run_config(&p).unwrap();
        assert_eq!(old.sac, c.sac);
        // one written when the precision sat at the top level: moved into sac
        let last = without.rfind(')').unwrap();
        let top = format!(
            "{}    compute: (conv_precision: Bf16),\n{}",
            &without[..last],
            &without[last..]
        );
        std::fs::write(&p, &top).unwrap();
        let old = load_run_config(&p).unwrap();
        assert_eq!(old.sac.compute.precision, ConvPrecision::Bf16);
        assert_eq!(old.legacy_compute, None);
        assert_eq!(
            old.label(),
            "rlatte-bf16",
            "an old bf16 run keeps its label"
        );
        // both forms, disagreeing: an error naming the old field
        let both = top.replace(
            "compute: (conv_precision: Bf16)",
            "compute: (conv_precision: F32)",
        );
        let both = both.replacen("sac: (", "sac: (compute: (precision: Bf16), ", 1);
        std::fs::write(&p, &both).unwrap();
        let e = load_run_config(&p).unwrap_err().to_string();
        assert!(e.contains("compute.conv_precision"), "{e}");
    }

    /// Every truncation and 512 random corruptions of a SAC run's config.ron,
    /// of a Dreamer run's and of a `--config` overlay: a config or an error
    /// naming the file, never a panic; hostile sizes are refused by
    /// validation, a huge file before it is read, and a long flat file is
    /// parsed in linear time.
    #[test]
    fn truncated_corrupted_and_huge_config_files_are_errors_not_panics() {
        use crate::mutation::mutate;
        let dir = tempfile::tempdir().unwrap();
        let sac = compose(&Request::default()).unwrap().0;
        let p = dir.path().join("config.ron");
        let s = mutate(&p, sac.to_ron().unwrap().as_bytes(), 512, false, |p| {
            run_identity(p)?;
            Ok(())
        });
        let dreamer = dreamer::compose(&Request::default()).unwrap();
        let d = mutate(&p, dreamer.to_ron().unwrap().as_bytes(), 512, false, |p| {
            run_identity(p)?;
            Ok(())
        });
        let over = dir.path().join("over.ron");
        let text = "(\n  env: (task: walker_walk, image_size: 84),\n  train: (seed: 3, replay: (capacity: 1000)),\n  sac: (batch_size: 128, hidden_dims: [256, 256]),\n)\n";
        let o = mutate(&over, text.as_bytes(), 512, false, |p| {
            let req = Request {
                config_file: Some(p.to_path_buf()),
                ..Request::default()
            };
            compose(&req)?;
            dreamer::compose(&req).map(drop).or_else(|e| {
                // a SAC overlay is not a Dreamer one: any error must still be located
                anyhow::ensure!(e.to_string().contains("over.ron"), "{e}");
                Ok(())
            })
        });
        assert!(s.total() > 2000 && d.total() > 1500 && o.total() > 600);

        for (field, value) in [
            ("sac.hidden_dims", "[1099511627776]"),
            ("sac.batch_size", "1099511627776"),
            ("train.replay.capacity", "1099511627776"),
            ("train.replay.frame_stack", "100000"),
            ("env.render", "(width: 1000000, height: 1000000)"),
        ] {
            let mut req = Request::default();
            req.flags.set("--x", field, value.into());
            let e = compose(&req).unwrap_err().to_string();
            assert!(e.contains(field.split('.').next().unwrap()), "{field}: {e}");
        }
        let f = std::fs::File::create(&p).unwrap();
        f.set_len(1 << 30).unwrap(); // sparse
        let e = load_run_config(&p).unwrap_err().to_string();
        assert!(
            e.contains("config.ron") && e.contains("not a config file"),
            "{e}"
        );
        // 50,000 fields in one struct: quadratic duplicate checks would take minutes
        let mut flat = String::from("(");
        for i in 0..50_000 {
            flat.push_str(&format!("f{i}: {i}, "));
        }
        flat.push(')');
        std::fs::write(&p, flat).unwrap();
        let e = load_run_config(&p).unwrap_err().to_string();
        assert!(e.contains("config.ron"), "{e}");
    }
}
