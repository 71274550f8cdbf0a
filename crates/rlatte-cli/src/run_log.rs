//! The logs of one training run, whatever its agent: `eval.csv`, the
//! episode rows of `train.csv`, TensorBoard scalars, the progress bar, and
//! the first error any of these writes hit ([`RunLog`]). SAC's and Dreamer's
//! observers (`commands/train.rs`, `commands/dreamer.rs`) each hold one and
//! add their own per-update rows. A failing log write never interrupts an
//! update: it is kept and reported when the run ends ([`RunLog::finish`]),
//! after the training loop's own error.

use std::time::Instant;

use anyhow::{Context, Result};
use rlatte_sac::{EpisodeMetrics, EvalMetrics};

use crate::csv::{CsvWriter, EvalRow, TrainRow, TrainRowKind};
use crate::progress::TrainProgress;
use crate::run_dir::{files, RunDir};
use crate::tensorboard::TensorBoard;

/// Where a resumed run starts.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Resumed {
    /// Env steps at the checkpoint.
    pub env_step: u64,
    /// The evaluation at that step was done before the checkpoint.
    pub eval_done: bool,
}

/// How a training loop ended, for [`RunLog::finish`].
pub(crate) struct RunEnd {
    /// Env steps done.
    pub env_steps: u64,
    /// Stopped by a signal (an interrupted checkpoint was written).
    pub interrupted: bool,
    /// What the final log line says after "done: ".
    pub done: String,
}

/// `", last eval return R"`, or nothing before the first evaluation.
pub(crate) fn last_eval_text(last: Option<&EvalMetrics>) -> String {
    last.map(|e| format!(", last eval return {:.2}", e.mean_return))
        .unwrap_or_default()
}

/// The logs a run writes (see the module docs).
pub(crate) struct RunLog {
    eval: CsvWriter<EvalRow>,
    train: CsvWriter<TrainRow>,
    progress: TrainProgress,
    started: Instant,
    tensorboard: Option<TensorBoard>,
    error: Option<anyhow::Error>,
}

impl RunLog {
    /// Open the logs of `run`. On resume, what was logged after the
    /// checkpoint is dropped first (the resumed run logs it again): the CSV
    /// files are trimmed, then a new TensorBoard event file gets the rows
    /// they keep at the resume step. `progress` starts where the run does.
    pub fn open(
        run: &RunDir,
        resumed: Option<Resumed>,
        tensorboard: bool,
        progress: TrainProgress,
    ) -> Result<Self> {
        let at = resumed.map(|r| r.env_step);
        let eval_keep = resumed.map(|r| r.env_step + u64::from(r.eval_done));
        let eval = CsvWriter::open(&run.file(files::EVAL_CSV), eval_keep)?;
        let train = CsvWriter::open(&run.file(files::TRAIN_CSV), at)?;
        let tensorboard = if tensorboard {
            Some(open_tensorboard(run, at)?)
        } else {
            None
        };
        Ok(Self {
            eval,
            train,
            progress,
            started: Instant::now(),
            tensorboard,
            error: None,
        })
    }

    /// Keep `r`'s error if it is the first.
    pub fn record<T>(&mut self, r: Result<T>) {
        if let (Err(e), true) = (r, self.error.is_none()) {
            self.error = Some(e);
        }
    }

    /// Seconds since the logs were opened (the `wall_s` of every row).
    pub fn wall_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Move the progress bar to `env_step` (and `updates` done, if given).
    pub fn progress(&mut self, env_step: u64, updates: Option<u64>) {
        self.progress.update(env_step, updates);
    }

    /// Append `row` to `train.csv`.
    pub fn train_row(&mut self, row: &TrainRow) {
        let r = self.train.write(row);
        self.record(r);
    }

    /// Log `values` (tag, value; `None` skipped) to TensorBoard at `step`,
    /// flushing after them if `flush`.
    pub fn scalars(&mut self, step: u64, values: &[(&str, Option<f64>)], flush: bool) {
        let Some(tb) = self.tensorboard.as_mut() else {
            return;
        };
        let mut r = Ok(());
        for (tag, v) in values {
            if let (Some(v), true) = (v, r.is_ok()) {
                r = tb.scalar(tag, step, *v);
            }
        }
        if flush && r.is_ok() {
            r = tb.flush();
        }
        self.record(r);
    }

    /// An episode ended: its `train.csv` row, its TensorBoard scalars and the
    /// progress bar.
    pub fn episode(&mut self, m: &EpisodeMetrics) {
        self.progress.episode(m.episode_return);
        let row = TrainRow {
            kind: Some(TrainRowKind::Episode),
            env_step: m.total_env_steps,
            episode: Some(m.episode),
            episode_return: Some(m.episode_return),
            episode_length: Some(m.agent_steps),
            agent_steps_per_sec: Some(m.agent_steps_per_sec),
            wall_s: self.wall_s(),
            ..TrainRow::default()
        };
        self.train_row(&row);
        self.scalars(
            m.total_env_steps,
            &[
                ("train/episode_return", Some(m.episode_return)),
                ("train/agent_steps_per_sec", Some(m.agent_steps_per_sec)),
            ],
            true,
        );
        self.progress.update(m.total_env_steps, None);
    }

    /// An evaluation: one log line (as every agent's runs print it), its
    /// `eval.csv` row and its TensorBoard scalars.
    pub fn eval(&mut self, m: &EvalMetrics) {
        let row = EvalRow::from_metrics(m);
        tracing::info!(
            "eval  env_step {:>8}  return {:>8.2} ± {:<7.2} ({} episodes)",
            row.env_step,
            row.mean_return,
            row.std_return,
            row.episodes
        );
        let std = row.std_return;
        let r = self.eval.write(&row);
        self.record(r);
        self.scalars(
            m.env_steps,
            &[
                ("eval/mean_return", Some(m.mean_return)),
                ("eval/std_return", Some(std)),
            ],
            true,
        );
    }

    /// The end of the run: flush TensorBoard, close the progress bar, report
    /// the loop's error, then a logging error, then an interruption (exit 75
    /// with the resume command), else mark the run folder finished.
    pub fn finish<E>(self, run: &RunDir, end: std::result::Result<RunEnd, E>) -> Result<()>
    where
        E: std::error::Error + Send + Sync + 'static,
    {
        let RunLog {
            progress,
            tensorboard,
            mut error,
            ..
        } = self;
        if let Some(mut tb) = tensorboard {
            if let (Err(e), None) = (tb.flush(), &error) {
                error = Some(e);
            }
        }
        progress.finish();
        let end = end.context("training failed")?;
        if let Some(e) = error {
            return Err(e.context("writing the run's CSV or TensorBoard files failed"));
        }
        if end.interrupted {
            return Err(crate::signals::Interrupted(format!(
                "signal received; checkpoint written at env step {} in {}; continue with `rlatte train --resume {}`",
                end.env_steps,
                run.checkpoints().display(),
                run.path().display()
            ))
            .into());
        }
        run.mark_finished(end.env_steps)?;
        tracing::info!("done: {}; run folder {}", end.done, run.path().display());
        Ok(())
    }
}

/// A new TensorBoard event file for `run`; on resume at `resumed_at` it
/// starts with the evaluation and episode rows the CSV files keep from that
/// step on, so the event files together hold every row once.
fn open_tensorboard(run: &RunDir, resumed_at: Option<u64>) -> Result<TensorBoard> {
    let Some(at) = resumed_at else {
        return TensorBoard::create(run.path(), None);
    };
    let mut tb = TensorBoard::create(run.path(), Some(at))?;
    for row in crate::csv::read_eval(&run.file(files::EVAL_CSV))? {
        if row.env_step >= at {
            tb.scalar("eval/mean_return", row.env_step, row.mean_return)?;
            tb.scalar("eval/std_return", row.env_step, row.std_return)?;
        }
    }
    for (step, ret, sps) in crate::csv::read_episodes(&run.file(files::TRAIN_CSV))? {
        if step >= at {
            tb.scalar("train/episode_return", step, ret)?;
            tb.scalar("train/agent_steps_per_sec", step, sps)?;
        }
    }
    tb.flush()?;
    Ok(tb)
}
