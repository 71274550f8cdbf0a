//! `rlatte train --agent dreamer`: a Dreamer run (rlatte-dreamer) in a run
//! folder like SAC's: `config.ron` (a [`DreamerExperiment`]), the git commit,
//! `machine.csv`, `eval.csv` (the learning curve, as SAC's, so `plot` reads
//! it), `train.csv` (episode rows), `dreamer.csv` (training-step metrics),
//! TensorBoard events, and `checkpoints/` (the newest periodic one and
//! `final`, with a `latest` pointer); `train --resume DIR` continues it. The
//! run holds the folder's lock; SIGTERM/SIGINT checkpoint and exit 75.
//! [`load`] reads a run's latest agent back for `rlatte eval`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use rlatte_dreamer::{
    read_dreamer_checkpoint, write_dreamer_checkpoint, DreamerAgent, DreamerCheckpoint,
    DreamerCheckpointKind, DreamerCheckpointSink, DreamerObserver, DreamerTrainer,
    LoadedDreamerCheckpoint, TrainStepMetrics,
};
use rlatte_envs::Env;
use rlatte_sac::{EpisodeMetrics, EvalMetrics, StepCounter, StopFlag};

use crate::config::dreamer::{self as config, DreamerExperiment};
use crate::csv::{CsvWriter, DreamerStepRow};
use crate::progress::TrainProgress;
use crate::run_dir::{self, files, RunDir};
use crate::run_lock::RunLock;
use crate::run_log::{last_eval_text, Resumed, RunEnd, RunLog};

/// `<runs-root>/<task>__dreamer__s<seed>__<time>`.
pub fn default_run_dir(root: &Path, cfg: &DreamerExperiment) -> PathBuf {
    root.join(run_dir::run_name(
        cfg.env.task.name(),
        cfg.label(),
        cfg.train.seed,
        &run_dir::timestamp(),
    ))
}

/// Start a Dreamer run with the resolved `cfg` in `dir`; with
/// `restart_attempt`, `dir` holds an attempt that ended before its first
/// checkpoint, cleared (once the folder's lock is held) before starting again.
pub fn fresh(
    cfg: &DreamerExperiment,
    dir: &Path,
    device: &Device,
    restart_attempt: bool,
    stop: StopFlag,
) -> Result<()> {
    RunDir::ensure_free(dir, restart_attempt)?;
    // Everything that can be checked is checked before the run folder exists.
    let mut env = crate::envs::dreamer(cfg)?;
    let mut eval_env = crate::envs::dreamer(cfg)?;
    let mut trainer = DreamerTrainer::new(&cfg.dreamer, &cfg.train, env.spec(), device)
        .context("the configuration does not fit the environment")?;
    let (run, _lock) = RunDir::start(dir, &cfg.to_ron()?, restart_attempt)?;
    tracing::info!(
        "training dreamer on {} (seed {}, {} env steps) in {}",
        cfg.env.task,
        cfg.train.seed,
        cfg.train.env_steps,
        run.path().display()
    );
    drive(
        cfg,
        &run,
        &mut trainer,
        &mut *env,
        &mut *eval_env,
        None,
        stop,
    )
}

/// Continue the Dreamer run in `dir` from its latest checkpoint, to
/// `env_steps` when given (a larger budget extends a finished run).
pub fn resume(dir: &Path, env_steps: Option<u64>, device: &Device, stop: StopFlag) -> Result<()> {
    let run = RunDir::open(dir)?;
    let _lock = RunLock::acquire(run.path())?;
    let mut cfg = config::load_run_config(&run.file(files::CONFIG))?;
    let (latest, ckpt) = read_latest(&run, device, true, || {
        format!(
            "delete the folder and start again with `train --agent dreamer --run-dir {}`",
            dir.display()
        )
    })?;
    let start = ckpt.meta.state.counter.env_steps();
    // A checkpoint at an episode end precedes the evaluation at its step,
    // unless that evaluation was done (the final checkpoint follows it).
    let eval_done = ckpt.meta.state.next_eval_at > start;
    let budget = env_steps.unwrap_or(cfg.train.env_steps);
    if start >= budget {
        bail!(
            "{} already reached {start} env steps (budget {budget}); pass a larger --env-steps to extend it",
            dir.display()
        );
    }
    if let Some(steps) = env_steps {
        cfg.train.env_steps = steps;
        crate::atomic_file::write(&run.file(files::CONFIG), cfg.to_ron()?)?;
    }
    if run.file(files::DONE).exists() {
        std::fs::remove_file(run.file(files::DONE))?;
    }
    let mut env = crate::envs::dreamer(&cfg)?;
    let mut eval_env = crate::envs::dreamer(&cfg)?;
    let mut trainer =
        DreamerTrainer::resume(ckpt, device).context("the checkpoint cannot be resumed")?;
    trainer.set_env_steps(cfg.train.env_steps);
    tracing::info!(
        "resuming {} from {} at env step {start}",
        run.path().display(),
        latest.display()
    );
    drive(
        &cfg,
        &run,
        &mut trainer,
        &mut *env,
        &mut *eval_env,
        Some(Resumed {
            env_step: start,
            eval_done,
        }),
        stop,
    )
}

/// A trained Dreamer agent read from a run folder's latest checkpoint
/// (without its replay), for `rlatte eval`.
pub struct LoadedDreamer {
    /// The run's configuration.
    pub cfg: DreamerExperiment,
    /// The agent.
    pub agent: DreamerAgent,
    /// The checkpoint folder it came from.
    pub checkpoint: PathBuf,
    /// Env steps of training at that checkpoint.
    pub env_steps: u64,
}

/// Load the latest checkpoint of the Dreamer run in `dir` and build its
/// environment (64×64 frames, the run's action repeat). The checkpoint's env
/// must be the one `config.ron` builds (same action size and frames).
pub fn load(dir: &Path, device: &Device) -> Result<(LoadedDreamer, Box<dyn Env>)> {
    let run = RunDir::open(dir)?;
    let cfg = config::load_run_config(&run.file(files::CONFIG))?;
    let (latest, ckpt) = read_latest(&run, device, false, || {
        "a Dreamer run has one after `train.checkpoint_every_env_steps`".to_string()
    })?;
    let env = crate::envs::dreamer(&cfg)?;
    let (spec, saved) = (env.spec(), &ckpt.meta.spec);
    if spec.action_dim() != saved.action_dim() || spec.pixels != saved.pixels {
        bail!(
            "{}: the checkpoint was trained on `{}` ({} actions, frames {:?}) but config.ron builds `{}` ({} actions, frames {:?})",
            latest.display(),
            saved.name,
            saved.action_dim(),
            saved.pixels,
            spec.name,
            spec.action_dim(),
            spec.pixels
        );
    }
    let mut agent = DreamerAgent::new(
        &ckpt.meta.dreamer,
        saved.action_dim(),
        ckpt.meta.train.seed,
        device,
    )?;
    agent
        .load_state_tensors(&ckpt.agent_state)
        .with_context(|| format!("cannot load {}", latest.display()))?;
    let env_steps = ckpt.meta.state.counter.env_steps();
    Ok((
        LoadedDreamer {
            cfg,
            agent,
            checkpoint: latest,
            env_steps,
        },
        env,
    ))
}

/// The run's latest checkpoint folder and what it holds (the replay only
/// `with_replay`); no checkpoint is an error ending with `hint()`.
fn read_latest(
    run: &RunDir,
    device: &Device,
    with_replay: bool,
    hint: impl FnOnce() -> String,
) -> Result<(PathBuf, LoadedDreamerCheckpoint)> {
    let latest = rlatte_sac::DirCheckpointSink::latest(&run.checkpoints())?
        .with_context(|| format!("{} has no checkpoint yet; {}", run.path().display(), hint()))?;
    let ckpt = read_dreamer_checkpoint(&latest, device, with_replay)
        .with_context(|| format!("cannot read checkpoint {}", latest.display()))?;
    Ok((latest, ckpt))
}

/// Keeps the newest periodic checkpoint and `final`, with a `latest` pointer.
struct Sink {
    root: PathBuf,
}

impl DreamerCheckpointSink for Sink {
    fn save(
        &mut self,
        ckpt: &DreamerCheckpoint<'_>,
        kind: DreamerCheckpointKind,
    ) -> rlatte_dreamer::Result<()> {
        let name = match kind {
            DreamerCheckpointKind::Final => "final".to_string(),
            _ => format!("step-{:010}", ckpt.state.counter.env_steps()),
        };
        let dir = self.root.join(&name);
        write_dreamer_checkpoint(ckpt, kind, &dir)?;
        rlatte_sac::fileio::atomic_write(&self.root.join("latest"), |w| {
            std::io::Write::write_all(w, name.as_bytes())
        })?;
        run_dir::prune_checkpoints(&self.root, &dir);
        Ok(())
    }
}

/// Dreamer's observer: the run's logs and `dreamer.csv`.
struct Observer {
    log: RunLog,
    steps: CsvWriter<DreamerStepRow>,
    update_every: u64,
}

impl DreamerObserver for Observer {
    fn on_episode(&mut self, m: &EpisodeMetrics) {
        self.log.episode(m);
    }

    fn on_train_step(&mut self, m: &TrainStepMetrics, at: &StepCounter) {
        let env_step = at.env_steps();
        self.log.progress(env_step, Some(m.train_step + 1));
        if !m.train_step.is_multiple_of(self.update_every) {
            return;
        }
        let row = DreamerStepRow {
            env_step,
            metrics: m.clone(),
            wall_s: self.log.wall_s(),
        };
        let r = self.steps.write(&row);
        self.log.record(r);
        let f = |x: f32| Some(f64::from(x));
        self.log.scalars(
            env_step,
            &[
                ("dreamer/model_loss", f(m.model_loss)),
                ("dreamer/image_log_lik", f(m.image_log_lik)),
                ("dreamer/reward_log_lik", f(m.reward_log_lik)),
                ("dreamer/kl", f(m.kl)),
                ("dreamer/actor_loss", f(m.actor_loss)),
                ("dreamer/value_loss", f(m.value_loss)),
                ("dreamer/imagined_reward", f(m.imagined_reward)),
                ("dreamer/actor_std", f(m.actor_std)),
            ],
            false,
        );
    }

    fn on_eval(&mut self, m: &EvalMetrics) {
        self.log.eval(m);
    }
}

fn drive(
    cfg: &DreamerExperiment,
    run: &RunDir,
    trainer: &mut DreamerTrainer,
    env: &mut dyn Env,
    eval_env: &mut dyn Env,
    resumed: Option<Resumed>,
    stop: StopFlag,
) -> Result<()> {
    let start = resumed.map_or(0, |r| r.env_step);
    let progress = TrainProgress::new(start, cfg.train.env_steps, trainer.agent().train_steps());
    let mut obs = Observer {
        log: RunLog::open(run, resumed, cfg.log.tensorboard, progress)?,
        // On resume, the rows of training steps after the checkpoint are
        // dropped too (they are logged again); a checkpoint may fall inside a
        // round, so they are told apart by training step, not env step.
        steps: CsvWriter::open(
            &run.file(files::DREAMER_CSV),
            resumed.map(|_| trainer.agent().train_steps()),
        )?,
        update_every: cfg.log.update_every.max(1),
    };
    run.record_machine(start, cfg.dreamer.compute)?;
    let mut sink = Sink {
        root: run.checkpoints(),
    };
    std::fs::create_dir_all(&sink.root)
        .with_context(|| format!("cannot create {}", sink.root.display()))?;
    trainer.set_stop_flag(stop);
    let result = trainer.run(env, eval_env, &mut obs, &mut sink);
    let end = result.map(|s| RunEnd {
        env_steps: s.env_steps,
        interrupted: s.interrupted,
        done: format!(
            "{} env steps{}",
            s.env_steps,
            last_eval_text(s.last_eval.as_ref())
        ),
    });
    obs.log.finish(run, end)
}
