//! `rlatte bc`: offline behaviour cloning from a dataset written by
//! `rlatte collect` (the paper's Figure 4 and Appendix A).
//!
//! One invocation runs one architecture: every learning rate (the search list
//! with `--lr-search`, else `--lr`) × every seed, each on a fresh rlatte-sac
//! actor, all on the same validation split. Each run writes
//! `<out>/lr<lr>_seed<seed>/bc.csv` with `epoch,lr,seed,train_nll,val_nll,val_mse,env_return`
//! (epoch 0 = before training; `env_return` only at checkpoints), and
//! `<out>/summary.json` names the selected learning rate. The environment
//! return of the cloned policy needs the expert's run folder (from the
//! dataset's sidecar `<data>.json`, or `--env-run-dir`) to rebuild its task.

use crate::device::DeviceArg;
use crate::bc_files::{BcRow, BcSummary, CollectMeta, BC_CSV, BC_HEADER};
use crate::config::{load_run_config, ExperimentConfig};
use crate::envs;
use crate::run_dir::{files, RunDir};
use anyhow::{bail, Context, Result};
use rlatte_bc::sac::{ReplayDataset, SacBcPolicy};
use rlatte_bc::{
    run_study, AugmentationKind, BcArchitecture, BcConfig, BcDataset, BcError, BcObserver, BcPolicy,
    ClonedPolicy, EpochMetrics, PixelShape, RunId,
};
use rlatte_envs::wrappers::ActionRepeat;
use rlatte_envs::{run_episode, Env, Observe, PolicyObs};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Encoder choices of `rlatte bc`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BcEncoderKind {
    /// The R-LAtte attention encoder.
    Rlatte,
    /// RAD's (SAC-AE) pixel encoder.
    Pixel,
}

/// Flags of `rlatte bc`.
#[derive(Debug, Clone, clap::Args)]
pub struct BcArgs {
    #[command(flatten)]
    pub device: DeviceArg,
    /// Dataset written by `rlatte collect`.
    #[arg(long, value_name = "FILE")]
    pub data: PathBuf,
    /// Encoder of the cloned actor.
    #[arg(long, value_enum, default_value = "rlatte")]
    pub encoder: BcEncoderKind,
    /// Conv filters (32, or 64 for RAD's wide variant).
    #[arg(long, default_value_t = 32)]
    pub filters: usize,
    /// Augmentation of training batches.
    #[arg(long, default_value = "none", value_name = "none|crop")]
    pub aug: AugmentationKind,
    /// Learning rate without a search [default: 3e-4].
    #[arg(long)]
    pub lr: Option<f64>,
    /// Try every learning rate of {1e-3, 3e-4, 3e-3}.
    #[arg(long)]
    pub lr_search: bool,
    /// Number of seeds (first-seed, first-seed + 1, ...).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// The first seed (to add seeds to an earlier study in the same --out).
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Passes over the training split.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Minibatch size [default: 128].
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Side of the encoder input (frames are cropped to it) [default: 84].
    #[arg(long, default_value_t = 84)]
    pub input_size: usize,
    /// Episodes per environment evaluation of the cloned policy (0: no environment evaluation).
    #[arg(long, default_value_t = 10)]
    pub eval_episodes: usize,
    /// Evaluate the environment return every this many epochs (and after the last).
    #[arg(long)]
    pub eval_every: Option<usize>,
    /// Expert run folder whose task and action repeat the evaluation uses
    /// [default: the `run_dir` of `<data>.json`].
    #[arg(long, value_name = "DIR")]
    pub env_run_dir: Option<PathBuf>,
    /// Convolution arithmetic, f32 or bf16 [default: f32]; bf16 is experimental (AMX).
    #[arg(long)]
    pub conv_precision: Option<rlatte_nn::kernels::ConvPrecision>,
    /// Output folder [default: runs/bc/<data file stem>/<encoder>-<filters>-<aug>].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

impl BcArgs {
    fn config(&self) -> Result<BcConfig> {
        let architecture = match self.encoder {
            BcEncoderKind::Rlatte => BcArchitecture::RLatte {
                num_filters: self.filters,
            },
            BcEncoderKind::Pixel => BcArchitecture::Pixel {
                num_filters: self.filters,
            },
        };
        let d = BcConfig::default();
        let cfg = BcConfig {
            architecture,
            augmentation: self.aug,
            lr: self.lr.unwrap_or(d.lr),
            epochs: self.epochs.unwrap_or(d.epochs),
            batch_size: self.batch_size.unwrap_or(d.batch_size),
            seeds: (self.first_seed..self.first_seed + self.seeds).collect(),
            eval_episodes: self.eval_episodes,
            eval_every_epochs: self.eval_every.unwrap_or(d.eval_every_epochs),
            compute: d
                .compute
                .with_precision(self.conv_precision.unwrap_or(d.compute.precision)),
            ..d
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Writes one bc.csv per run and evaluates the cloned policy in the environment.
struct CliObserver {
    out: PathBuf,
    csv: Option<std::io::BufWriter<std::fs::File>>,
    env: Option<EnvEval>,
    error: Option<anyhow::Error>,
}

/// The task the expert ran on, built lazily.
struct EnvEval {
    cfg: ExperimentConfig,
    env: Option<Box<dyn Env>>,
}

impl EnvEval {
    fn mean_return(&mut self, policy: &ClonedPolicy<'_>, episodes: usize) -> Result<f64> {
        if self.env.is_none() {
            let env = ActionRepeat::new(
                envs::dmc(&self.cfg, true)?,
                self.cfg.train.action_repeat as usize,
            )?;
            self.env = Some(Box::new(env));
        }
        let env = self.env.as_mut().expect("built above");
        let spec = env.spec().clone();
        let frame = spec
            .pixels
            .context("the evaluation task renders no pixels")?;
        let shape = policy.obs_shape();
        if frame.channels == 0
            || shape.channels % frame.channels != 0
            || (frame.height, frame.width) != (shape.height, shape.width)
        {
            bail!(
                "the evaluation task renders {}x{}x{} frames but the dataset stacks [{}, {}, {}]",
                frame.channels,
                frame.height,
                frame.width,
                shape.channels,
                shape.height,
                shape.width
            );
        }
        let k = shape.channels / frame.channels;
        let observe = Observe::Pixels {
            frames: k,
            resize: None,
        };
        let mut total = 0.0;
        for ep in 0..episodes {
            let episode = run_episode(&mut **env, 2_000_000 + ep as u64, observe, |obs| {
                match obs {
                    PolicyObs::Pixels(p) => Ok(policy.act(p)?),
                    PolicyObs::State(_) => bail!("the cloned policy acts on pixels"),
                }
            })?;
            total += episode.episode_return;
        }
        Ok(total / episodes.max(1) as f64)
    }
}

fn run_folder(out: &Path, run: RunId) -> PathBuf {
    out.join(format!("lr{:e}_seed{}", run.lr, run.seed))
}

impl BcObserver for CliObserver {
    fn on_run_start(&mut self, run: RunId) {
        let dir = run_folder(&self.out, run);
        let opened = std::fs::create_dir_all(&dir)
            .and_then(|_| std::fs::File::create(dir.join(BC_CSV)))
            .map(std::io::BufWriter::new)
            .and_then(|mut w| {
                writeln!(w, "{}", BC_HEADER.join(","))?;
                Ok(w)
            });
        match opened {
            Ok(w) => self.csv = Some(w),
            Err(e) => {
                self.csv = None;
                self.error.get_or_insert(anyhow::anyhow!(
                    "cannot write {}/bc.csv: {e}",
                    dir.display()
                ));
            }
        }
        tracing::info!("run lr {:e} seed {} -> {}", run.lr, run.seed, dir.display());
    }

    fn on_epoch(&mut self, run: RunId, m: &EpochMetrics) {
        if let Some(w) = self.csv.as_mut() {
            let row = BcRow {
                epoch: m.epoch as u64,
                lr: run.lr,
                seed: run.seed,
                train_nll: m.train_nll,
                val_nll: m.val_nll,
                val_mse: m.val_mse,
                env_return: m.env_return,
            };
            let row = writeln!(w, "{}", row.to_csv_line()).and_then(|_| w.flush());
            if let Err(e) = row {
                self.error
                    .get_or_insert(anyhow::anyhow!("cannot write bc.csv: {e}"));
            }
        }
        tracing::info!(
            "lr {:e} seed {} epoch {}: train_nll {} val_nll {:.4} val_mse {:.5}{}",
            run.lr,
            run.seed,
            m.epoch,
            m.train_nll
                .map(|x| format!("{x:.4}"))
                .unwrap_or_else(|| "-".into()),
            m.val_nll,
            m.val_mse,
            m.env_return
                .map(|r| format!(" env_return {r:.1}"))
                .unwrap_or_default()
        );
    }

    fn evaluate_return(
        &mut self,
        _run: RunId,
        _epoch: usize,
        policy: &ClonedPolicy<'_>,
        episodes: usize,
    ) -> rlatte_bc::Result<Option<f64>> {
        match (&mut self.env, episodes) {
            (Some(env), n) if n > 0 => env
                .mean_return(policy, n)
                .map(Some)
                .map_err(|e| BcError::External(format!("environment evaluation failed: {e:#}"))),
            _ => Ok(None),
        }
    }
}

/// The expert's run configuration, for the environment evaluation.
fn env_config(args: &BcArgs) -> Result<Option<ExperimentConfig>> {
    if args.eval_episodes == 0 {
        return Ok(None);
    }
    let dir = match &args.env_run_dir {
        Some(d) => d.clone(),
        None => {
            CollectMeta::read_for(&args.data)
                .with_context(|| {
                    format!(
                        "cannot find the expert's task in {}; pass --env-run-dir DIR or --eval-episodes 0",
                        CollectMeta::path_of(&args.data).display()
                    )
                })?
                .run_dir
        }
    };
    let run = RunDir::open(&dir)?;
    Ok(Some(load_run_config(&run.file(files::CONFIG))?))
}

/// Run `rlatte bc`.
pub fn run(args: &BcArgs) -> Result<()> {
    let cfg = args.config()?;
    if cfg.compute.precision == rlatte_nn::kernels::ConvPrecision::Bf16
        && !rlatte_nn::kernels::bf16_convs_available()
    {
        tracing::warn!("bf16 convolutions need AMX-BF16; this CPU runs them in fp32");
    }
    let data = ReplayDataset::load(&args.data)
        .with_context(|| format!("cannot use {} as a dataset", args.data.display()))?;
    let shape = data.obs_shape();
    let input = PixelShape {
        channels: shape.channels,
        height: args.input_size,
        width: args.input_size,
    };
    let env = env_config(args)?.map(|cfg| EnvEval { cfg, env: None });
    let out = match &args.out {
        Some(o) => o.clone(),
        None => {
            let stem = args
                .data
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "data".into());
            PathBuf::from("runs/bc").join(stem).join(format!(
                "{}-{}",
                cfg.architecture.label(),
                cfg.augmentation.as_str()
            ))
        }
    };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let lrs = if args.lr_search {
        cfg.lr_search.clone()
    } else {
        vec![cfg.lr]
    };
    tracing::info!(
        "behaviour cloning {} ({} aug) on {}: {} transitions in {} episodes of {:?}, input {}x{}, lrs {:?}, seeds {:?}, {} epochs",
        cfg.architecture.label(),
        cfg.augmentation.as_str(),
        args.data.display(),
        data.len(),
        data.num_episodes(),
        shape,
        input.height,
        input.width,
        lrs,
        cfg.seeds,
        cfg.epochs
    );
    let device = args.device.device.open()?;
    let action_dim = data.action_dim();
    let mut params = 0usize;
    let mut build = |seed: u64| -> rlatte_bc::Result<Box<dyn BcPolicy>> {
        let p = SacBcPolicy::for_architecture(
            cfg.architecture,
            input,
            action_dim,
            seed,
            cfg.compute,
            &device,
        )?;
        params = p.num_params();
        Ok(Box::new(p))
    };
    let mut observer = CliObserver {
        out: out.clone(),
        csv: None,
        env,
        error: None,
    };
    let report = run_study(&cfg, &lrs, &data, &mut build, &mut observer)?;
    if let Some(e) = observer.error.take() {
        return Err(e);
    }
    let mut finals: BTreeMap<String, Vec<(u64, f64, f64)>> = BTreeMap::new();
    for r in &report.runs {
        finals.entry(format!("{:e}", r.run.lr)).or_default().push((
            r.run.seed,
            r.final_val_nll(),
            r.final_val_mse(),
        ));
    }
    BcSummary {
        data: args.data.clone(),
        architecture: Some(cfg.architecture.label().to_string()),
        augmentation: Some(cfg.augmentation.as_str().to_string()),
        params,
        transitions: data.len(),
        episodes: data.num_episodes(),
        epochs: cfg.epochs,
        best_lr: report.best_lr,
        final_seed_val_nll_val_mse: finals,
        config: format!("{cfg:?}"),
    }
    .write(&out)?;
    tracing::info!("best lr {:e}; results in {}", report.best_lr, out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: BcArgs,
    }

    fn parse(flags: &[&str]) -> BcArgs {
        let mut argv = vec!["bc", "--data", "d.replay"];
        argv.extend_from_slice(flags);
        Cli::try_parse_from(argv).unwrap().args
    }

    #[test]
    fn bc_aug_shift_is_a_clear_error() {
        let e = parse(&["--aug", "shift"]).config().unwrap_err().to_string();
        assert!(e.contains("none or crop"), "{e}");
        assert!(Cli::try_parse_from(["bc", "--data", "d", "--aug", "flip"]).is_err());
    }

    #[test]
    fn flags_map_to_the_figure4_configs() {
        let c = parse(&[]).config().unwrap();
        assert_eq!(c.architecture, BcArchitecture::RLatte { num_filters: 32 });
        assert_eq!(c.augmentation, AugmentationKind::None);
        assert_eq!(
            (c.lr, c.batch_size, c.seeds.clone()),
            (3e-4, 128, vec![0, 1, 2])
        );
        let c = parse(&[
            "--encoder",
            "pixel",
            "--filters",
            "64",
            "--aug",
            "crop",
            "--seeds",
            "1",
            "--epochs",
            "3",
            "--lr",
            "1e-3",
        ])
        .config()
        .unwrap();
        assert_eq!(c.architecture, BcArchitecture::Pixel { num_filters: 64 });
        assert_eq!(c.augmentation, AugmentationKind::Crop);
        assert_eq!((c.lr, c.epochs, c.seeds.clone()), (1e-3, 3, vec![0]));
        assert!(parse(&["--filters", "0"]).config().is_err());
        assert!(parse(&["--seeds", "0"]).config().is_err());
        let later = parse(&["--seeds", "2", "--first-seed", "1"]).config().unwrap();
        assert_eq!(later.seeds, vec![1, 2]);
    }

    #[test]
    fn sidecar_and_run_folders() {
        assert_eq!(
            CollectMeta::path_of(Path::new("data/w.replay")),
            PathBuf::from("data/w.replay.json")
        );
        let f = run_folder(Path::new("out"), RunId { lr: 3e-4, seed: 2 });
        assert_eq!(f, PathBuf::from("out/lr3e-4_seed2"));
    }
}
