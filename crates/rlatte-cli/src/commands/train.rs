//! `rlatte train`: compose and check the configuration, build the environment
//! stack and the trainer, create the run folder (config.ron and the git commit
//! first), then train with a progress bar, CSV logs and checkpoints; or resume
//! a run folder from its latest checkpoint. `--agent dreamer` runs Dreamer
//! instead (`commands/dreamer.rs`), in the same kind of run folder. SIGTERM or SIGINT stops a run
//! cleanly: checkpoint at the next agent step, exit status 75. A run holds its
//! folder's lock (`run_lock.rs`) while it writes there.

use crate::device::DeviceArg;
use super::common::ExperimentFlags;
use crate::config::{load_run_config, AgentKind, ExperimentConfig};
use crate::csv::{TrainRow, TrainRowKind};
use crate::envs;
use crate::progress::TrainProgress;
use crate::run_dir::{self, files, RunDir};
use crate::run_lock::RunLock;
use crate::run_log::{last_eval_text, Resumed, RunEnd, RunLog};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use rlatte_sac::checkpoint::read_checkpoint_dir;
use rlatte_sac::checkpoint::Checkpoint;
use rlatte_sac::{
    CheckpointKind, CheckpointSink, DirCheckpointSink, EpisodeMetrics, EvalMetrics, SacError,
    StepCounter, StopFlag, TrainObserver, Trainer, UpdateMetrics,
};
use std::path::{Path, PathBuf};

/// Arguments of `rlatte train`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub device: DeviceArg,
    #[command(flatten)]
    pub flags: ExperimentFlags,
    /// Run folder [default: <runs-root>/<task>__<label>__s<seed>__<time>].
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Where run folders are created when --run-dir is not given.
    #[arg(long, value_name = "DIR", default_value = "runs")]
    pub runs_root: PathBuf,
    /// Resume the run in DIR from its latest checkpoint (only --env-steps may change).
    #[arg(long, value_name = "DIR", conflicts_with = "run_dir")]
    pub resume: Option<PathBuf>,
    /// Stop (with an error) right after this many periodic checkpoints: an
    /// interruption on purpose, for tests and for training in chunks.
    #[arg(long, value_name = "N", hide = true)]
    pub stop_after_checkpoints: Option<u64>,
    /// With --run-dir: the folder holds an attempt that ended before its first
    /// checkpoint; clear its files (under the folder's lock) and start again.
    /// Set by `sweep`.
    #[arg(long, requires = "run_dir", hide = true)]
    pub restart_attempt: bool,
}

/// The run folder's checkpoint sink: keeps only the newest periodic
/// checkpoint (each holds the agent, its optimisers and the replay: up to
/// gigabytes), and optionally stops the run after N periodic checkpoints.
struct Sink {
    inner: DirCheckpointSink,
    root: PathBuf,
    stop_after: Option<u64>,
}

impl CheckpointSink for Sink {
    fn save(&mut self, ckpt: &Checkpoint<'_>, kind: &CheckpointKind) -> rlatte_sac::Result<()> {
        self.inner.save(ckpt, kind)?;
        let superseding = matches!(kind, CheckpointKind::Periodic | CheckpointKind::Interrupted);
        if let (true, Some(newest)) = (superseding, self.inner.written().last()) {
            run_dir::prune_checkpoints(&self.root, newest);
        }
        if matches!(kind, CheckpointKind::Final) {
            // `latest` names `final` now; the periodic ones are superseded.
            run_dir::prune_checkpoints(&self.root, &self.root.join("final"));
        }
        if matches!(kind, CheckpointKind::Periodic) {
            if let Some(n) = self.stop_after.as_mut() {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    return Err(SacError::Input(format!(
                        "stopped after a checkpoint at env step {} as asked (--stop-after-checkpoints)",
                        ckpt.state.counter.env_steps()
                    )));
                }
            }
        }
        Ok(())
    }
}

/// SAC's observer: the run's logs and its `update` rows of `train.csv`.
struct Observer {
    log: RunLog,
    update_every: u64,
}

impl TrainObserver for Observer {
    fn on_episode(&mut self, m: &EpisodeMetrics) {
        self.log.episode(m);
    }

    fn on_update(&mut self, m: &UpdateMetrics, at: &StepCounter) {
        let env_step = at.env_steps();
        self.log.progress(env_step, Some(m.update + 1));
        if !m.update.is_multiple_of(self.update_every) {
            return;
        }
        let row = TrainRow {
            kind: Some(TrainRowKind::Update),
            env_step,
            update: Some(m.update),
            critic_loss: Some(m.critic_loss),
            q1_mean: Some(m.q1_mean),
            target_q_mean: Some(m.target_q_mean),
            actor_loss: m.actor_loss,
            alpha_loss: m.alpha_loss,
            alpha: Some(m.alpha),
            entropy: m.entropy,
            sigma_abs_mean: m.sigma_abs_mean,
            wall_s: self.log.wall_s(),
            ..TrainRow::default()
        };
        self.log.train_row(&row);
        let f = |x: f32| Some(f64::from(x));
        self.log.scalars(
            env_step,
            &[
                ("train/critic_loss", f(m.critic_loss)),
                ("train/q1_mean", f(m.q1_mean)),
                ("train/target_q_mean", f(m.target_q_mean)),
                ("train/actor_loss", m.actor_loss.and_then(f)),
                ("train/alpha_loss", m.alpha_loss.and_then(f)),
                ("train/alpha", f(m.alpha)),
                ("train/entropy", m.entropy.and_then(f)),
                ("train/sigma_abs_mean", m.sigma_abs_mean.and_then(f)),
            ],
            false,
        );
    }

    fn on_eval(&mut self, m: &EvalMetrics) {
        self.log.eval(m);
    }
}

/// The default run folder of a configuration.
pub fn default_run_dir(root: &Path, cfg: &ExperimentConfig) -> PathBuf {
    root.join(run_dir::run_name(
        cfg.env.task.name(),
        &cfg.label(),
        cfg.train.seed,
        &run_dir::timestamp(),
    ))
}

/// Run the command.
pub fn run(args: &TrainArgs) -> Result<()> {
    let stop = crate::signals::stop_on_signals()?;
    let device = args.device.device.open()?;
    match &args.resume {
        Some(dir) if crate::config::dreamer::is_dreamer_run(&dir.join(files::CONFIG)) => {
            let f = &args.flags;
            if f.task.is_some()
                || f.agent.is_some_and(|a| a != AgentKind::Dreamer)
                || f.encoder.is_some()
                || f.variant.is_some()
                || f.aug.is_some()
                || f.seed.is_some()
                || f.conv_precision.is_some()
                || f.config.is_some()
            {
                bail!("a resumed run keeps its config.ron; only --env-steps may be given with --resume");
            }
            super::dreamer::resume(dir, f.env_steps, &device, stop)
        }
        Some(dir) => resume(args, dir, &device, stop),
        None if args.flags.agent == Some(AgentKind::Dreamer) => {
            let f = &args.flags;
            if f.encoder.is_some() || f.variant.is_some() || f.aug.is_some() || f.conv_precision.is_some() {
                bail!("--agent dreamer has its own networks: drop --encoder, --variant, --aug and --conv-precision");
            }
            if args.stop_after_checkpoints.is_some() {
                bail!("--agent dreamer does not take --stop-after-checkpoints");
            }
            let cfg = crate::config::dreamer::compose(&f.request()?)?;
            let dir = args
                .run_dir
                .clone()
                .unwrap_or_else(|| super::dreamer::default_run_dir(&args.runs_root, &cfg));
            super::dreamer::fresh(&cfg, &dir, &device, args.restart_attempt, stop)
        }
        None => {
            let cfg = args.flags.resolve()?;
            let dir = args
                .run_dir
                .clone()
                .unwrap_or_else(|| default_run_dir(&args.runs_root, &cfg));
            let how = Fresh {
                stop_after: args.stop_after_checkpoints,
                restart_attempt: args.restart_attempt,
            };
            fresh(&cfg, &dir, &device, how, stop)
        }
    }
}

/// How a fresh run starts.
#[derive(Debug, Clone, Copy, Default)]
pub struct Fresh {
    /// `--stop-after-checkpoints`.
    pub stop_after: Option<u64>,
    /// The folder holds an attempt that ended before its first checkpoint:
    /// clear it (once the folder's lock is held) and start again.
    pub restart_attempt: bool,
}

/// Start a run with the resolved configuration `cfg` in `dir`.
pub fn fresh(
    cfg: &ExperimentConfig,
    dir: &Path,
    device: &Device,
    how: Fresh,
    stop: StopFlag,
) -> Result<()> {
    RunDir::ensure_free(dir, how.restart_attempt)?;
    // Everything that can be checked is checked before the run folder exists.
    let mut env = envs::build(cfg)?;
    let mut eval_env = envs::build(cfg)?;
    let mut trainer = Trainer::new(&cfg.sac, &cfg.train, env.spec(), device)
        .context("the configuration does not fit the environment")?;
    let (run, _lock) = RunDir::start(dir, &cfg.to_ron()?, how.restart_attempt)?;
    tracing::info!(
        "training {} on {} (seed {}, {} env steps) in {}",
        cfg.label(),
        cfg.env.task,
        cfg.train.seed,
        cfg.train.total_env_steps,
        run.path().display()
    );
    let stop = Stopping {
        after_checkpoints: how.stop_after,
        flag: stop,
    };
    drive(cfg, &run, &mut trainer, &mut *env, &mut *eval_env, None, stop)
}

/// Resume the run in `dir` from its latest checkpoint (`args` may only change the budget).
pub fn resume(args: &TrainArgs, dir: &Path, device: &Device, stop: StopFlag) -> Result<()> {
    let f = &args.flags;
    if f.task.is_some()
        || f.agent.is_some()
        || f.encoder.is_some()
        || f.variant.is_some()
        || f.aug.is_some()
        || f.seed.is_some()
        || f.conv_precision.is_some()
        || f.config.is_some()
    {
        bail!("a resumed run keeps its config.ron; only --env-steps may be given with --resume");
    }
    let run = RunDir::open(dir)?;
    let _lock = RunLock::acquire(run.path())?;
    let mut cfg = load_run_config(&run.file(files::CONFIG))?;
    let latest = DirCheckpointSink::latest(&run.checkpoints())?.with_context(|| {
        format!(
            "{} has no checkpoint yet; delete the folder and start again with `train --run-dir {}`",
            dir.display(),
            dir.display()
        )
    })?;
    let mut ckpt = read_checkpoint_dir(&latest, device)
        .with_context(|| format!("cannot read checkpoint {}", latest.display()))?;
    // compute as config.ron says (a checkpoint written before `sac.compute`
    // existed says fp32, whatever the run trained with)
    ckpt.meta.sac.compute = cfg.sac.compute;
    let start = ckpt.meta.trainer.counter.env_steps();
    // The final checkpoint follows the last evaluation, a periodic one precedes
    // the evaluation at its step: keep that row only when it was done.
    let eval_done = ckpt.meta.trainer.next_eval_at > ckpt.meta.trainer.counter.agent_steps();
    let budget = f.env_steps.unwrap_or(cfg.train.total_env_steps);
    if start >= budget {
        bail!(
            "{} already reached {start} env steps (budget {budget}); pass a larger --env-steps to extend it",
            dir.display()
        );
    }
    if let Some(steps) = f.env_steps {
        cfg.train.total_env_steps = steps;
        cfg.validate_or_bail()?;
        crate::atomic_file::write(&run.file(files::CONFIG), cfg.to_ron()?)?;
    }
    if run.file(files::DONE).exists() {
        std::fs::remove_file(run.file(files::DONE))?;
    }
    let mut env = envs::build(&cfg)?;
    let mut eval_env = envs::build(&cfg)?;
    let mut trainer = Trainer::resume(ckpt, env.spec(), device)
        .context("the checkpoint does not fit the environment")?;
    trainer.set_total_env_steps(cfg.train.total_env_steps);
    tracing::info!(
        "resuming {} from {} at env step {start}",
        run.path().display(),
        latest.display()
    );
    let resumed = Resumed { env_step: start, eval_done };
    drive(
        &cfg,
        &run,
        &mut trainer,
        &mut *env,
        &mut *eval_env,
        Some(resumed),
        Stopping {
            after_checkpoints: args.stop_after_checkpoints,
            flag: stop,
        },
    )
}

/// When a run stops before its budget.
struct Stopping {
    /// `--stop-after-checkpoints`.
    after_checkpoints: Option<u64>,
    /// Raised by a signal: checkpoint at the next agent step and stop.
    flag: StopFlag,
}

fn drive(
    cfg: &ExperimentConfig,
    run: &RunDir,
    trainer: &mut Trainer,
    env: &mut dyn rlatte_envs::Env,
    eval_env: &mut dyn rlatte_envs::Env,
    resumed: Option<Resumed>,
    stop: Stopping,
) -> Result<()> {
    let start = resumed.map_or(0, |r| r.env_step);
    let progress = TrainProgress::new(
        start,
        cfg.train.total_env_steps,
        trainer.agent().updates(),
    );
    let mut obs = Observer {
        log: RunLog::open(run, resumed, cfg.log.tensorboard, progress)?,
        update_every: cfg.log.update_every.max(1),
    };
    run.record_machine(start, cfg.sac.compute)?;
    let mut sink = Sink {
        inner: DirCheckpointSink::new(run.checkpoints())?,
        root: run.checkpoints(),
        stop_after: stop.after_checkpoints,
    };
    trainer.set_stop_flag(stop.flag);
    let result = trainer.run(env, eval_env, &mut obs, &mut sink);
    let end = result.map(|s| RunEnd {
        env_steps: s.env_steps,
        interrupted: s.interrupted,
        done: format!(
            "{} env steps, {} episodes{}",
            s.env_steps,
            s.episodes,
            last_eval_text(s.last_eval.as_ref())
        ),
    });
    obs.log.finish(run, end)
}

