//! Typed CSV files of a run: `eval.csv` (the learning curve), `train.csv`
//! (per-episode and per-update metrics) and, for Dreamer, `dreamer.csv`
//! (per-training-step metrics), written row by row, appended on
//! resume, and read back by `plot` and by a resume (which drops the rows
//! logged after the checkpoint and logs the TensorBoard events from the
//! resume step again). Reading goes through the
//! `csv` crate (quoting, line ends, line numbers in errors); the cells are
//! numbers and plain words, so rows are written as comma-joined cells.

use anyhow::{bail, Context, Result};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// A reader over CSV `text` through the `csv` crate (quoted cells read as
/// their text, `\r\n` line ends, line positions), every row a record: the
/// header is the first, rows may differ in length (the readers check).
pub(crate) fn reader(text: &str) -> csv::Reader<&[u8]> {
    csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(text.as_bytes())
}

/// One record with its 1-based line, or an error naming `path` and the line.
pub(crate) fn located(
    r: csv::Result<csv::StringRecord>,
    path: &Path,
) -> Result<(u64, csv::StringRecord)> {
    match r {
        Ok(rec) => Ok((rec.position().map_or(0, |p| p.line()), rec)),
        Err(e) => {
            let line = e.position().map_or(0, |p| p.line());
            bail!("{}:{line}: not a CSV row ({e})", path.display())
        }
    }
}

/// The cells of a record; `None` for a blank line.
pub(crate) fn cells(rec: &csv::StringRecord) -> Option<Vec<&str>> {
    let c: Vec<&str> = rec.iter().collect();
    let blank = c.is_empty() || (c.len() == 1 && c[0].trim().is_empty());
    (!blank).then_some(c)
}

/// The first record of `rdr` joined by commas (the header line), or "".
pub(crate) fn header_line(rdr: &mut csv::Reader<&[u8]>, path: &Path) -> Result<String> {
    match rdr.records().next() {
        None => Ok(String::new()),
        Some(r) => Ok(located(r, path)?.1.iter().collect::<Vec<_>>().join(",")),
    }
}

/// A row type of a CSV file: a fixed header and typed cells.
pub trait CsvRow {
    /// Column names, in order.
    const HEADER: &'static [&'static str];
    /// Columns added to [`Self::HEADER`] after files were first written, newest
    /// last. A file whose header is today's without the newest n of them
    /// (an earlier version) is still read: on open it is rewritten with
    /// today's header, each kept cell under its column's name, the new
    /// columns empty.
    const ADDED_COLUMNS: &'static [&'static str] = &[];

    /// The headers of the earlier versions (see [`Self::ADDED_COLUMNS`]).
    fn older_headers() -> Vec<Vec<&'static str>> {
        (0..Self::ADDED_COLUMNS.len())
            .map(|keep| {
                let dropped = &Self::ADDED_COLUMNS[keep..];
                Self::HEADER
                    .iter()
                    .copied()
                    .filter(|h| !dropped.contains(h))
                    .collect()
            })
            .collect()
    }
    /// The cells of this row, in header order (empty string for "not applicable").
    fn cells(&self) -> Vec<String>;
    /// Whether a row read back from the file (`cells` in header order) was
    /// logged before a checkpoint taken at `at` (rows from `at` on are logged
    /// again by the resumed run); `None` when its step is unreadable. `at` is
    /// an env step unless the row type says otherwise.
    fn keep_on_resume(cells: &[&str], at: u64) -> Option<bool> {
        let col = Self::HEADER
            .iter()
            .position(|h| *h == "env_step")
            .unwrap_or(0);
        let step = cells.get(col)?.parse::<u64>().ok()?;
        Some(step < at)
    }
}

/// One evaluation: `env_step,mean_return,std_return,episodes`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalRow {
    /// Env steps (agent steps × action repeat) when the evaluation ran.
    pub env_step: u64,
    /// Mean episode return over the evaluation episodes.
    pub mean_return: f64,
    /// Standard deviation of the episode returns (population).
    pub std_return: f64,
    /// Number of evaluation episodes.
    pub episodes: usize,
}

impl EvalRow {
    /// The row of one evaluation.
    pub fn from_metrics(m: &rlatte_sac::EvalMetrics) -> Self {
        Self {
            env_step: m.env_steps,
            mean_return: m.mean_return,
            std_return: m.std_return(),
            episodes: m.returns.len(),
        }
    }
}

impl CsvRow for EvalRow {
    const HEADER: &'static [&'static str] = &["env_step", "mean_return", "std_return", "episodes"];
    fn cells(&self) -> Vec<String> {
        vec![
            self.env_step.to_string(),
            format!("{}", self.mean_return),
            format!("{}", self.std_return),
            self.episodes.to_string(),
        ]
    }
}

/// What one row of `train.csv` describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainRowKind {
    /// A finished training episode.
    Episode,
    /// One gradient update (logged every `log.update_every` updates).
    Update,
}

/// One row of `train.csv`: an episode or an update; cells that do not apply are empty.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrainRow {
    /// Episode or update.
    pub kind: Option<TrainRowKind>,
    /// Env steps so far.
    pub env_step: u64,
    /// Episode index (episode rows).
    pub episode: Option<u64>,
    /// Episode return (episode rows).
    pub episode_return: Option<f64>,
    /// Episode length in agent steps (episode rows).
    pub episode_length: Option<u64>,
    /// Agent steps per second over the episode (episode rows).
    pub agent_steps_per_sec: Option<f64>,
    /// Update index (update rows).
    pub update: Option<u64>,
    /// Critic loss (update rows).
    pub critic_loss: Option<f32>,
    /// Mean Q1 over the batch (update rows).
    pub q1_mean: Option<f32>,
    /// Mean bootstrap target (update rows).
    pub target_q_mean: Option<f32>,
    /// Actor loss, when the actor updated.
    pub actor_loss: Option<f32>,
    /// Temperature loss, when α updated.
    pub alpha_loss: Option<f32>,
    /// Temperature α.
    pub alpha: Option<f32>,
    /// Policy entropy estimate, when the actor updated.
    pub entropy: Option<f32>,
    /// Mean |σ| of R-LAtte's adaptive scale (update rows of encoders with σ).
    pub sigma_abs_mean: Option<f32>,
    /// Wall-clock seconds since the (re)start of the process.
    pub wall_s: f64,
}

fn opt<T: ToString>(v: Option<T>) -> String {
    v.map(|x| x.to_string()).unwrap_or_default()
}

impl CsvRow for TrainRow {
    const HEADER: &'static [&'static str] = &[
        "kind",
        "env_step",
        "episode",
        "episode_return",
        "episode_length",
        "agent_steps_per_sec",
        "update",
        "critic_loss",
        "q1_mean",
        "target_q_mean",
        "actor_loss",
        "alpha_loss",
        "alpha",
        "entropy",
        "sigma_abs_mean",
        "wall_s",
    ];
    const ADDED_COLUMNS: &'static [&'static str] = &["sigma_abs_mean"];
    fn cells(&self) -> Vec<String> {
        vec![
            match self.kind {
                Some(TrainRowKind::Episode) => "episode".into(),
                Some(TrainRowKind::Update) => "update".into(),
                None => String::new(),
            },
            self.env_step.to_string(),
            opt(self.episode),
            opt(self.episode_return),
            opt(self.episode_length),
            opt(self.agent_steps_per_sec.map(|x| format!("{x:.3}"))),
            opt(self.update),
            opt(self.critic_loss),
            opt(self.q1_mean),
            opt(self.target_q_mean),
            opt(self.actor_loss),
            opt(self.alpha_loss),
            opt(self.alpha),
            opt(self.entropy),
            opt(self.sigma_abs_mean),
            format!("{:.3}", self.wall_s),
        ]
    }
    /// Episodes that ended at the checkpoint's step were logged before it.
    fn keep_on_resume(cells: &[&str], at: u64) -> Option<bool> {
        let step = cells.get(1)?.parse::<u64>().ok()?;
        Some(match cells.first() {
            Some(&"episode") => step <= at,
            _ => step < at,
        })
    }
}

/// One Dreamer training step of `dreamer.csv` (every `log.update_every` steps):
/// the step's metrics as rlatte-dreamer returns them, with the env step and
/// the wall clock.
#[derive(Debug, Clone, PartialEq)]
pub struct DreamerStepRow {
    /// Env steps when the step ran.
    pub env_step: u64,
    /// What the step reported.
    pub metrics: rlatte_dreamer::TrainStepMetrics,
    /// Wall-clock seconds since the (re)start of the process.
    pub wall_s: f64,
}

impl CsvRow for DreamerStepRow {
    const HEADER: &'static [&'static str] = &[
        "env_step",
        "train_step",
        "model_loss",
        "image_log_lik",
        "reward_log_lik",
        "kl",
        "actor_loss",
        "value_loss",
        "imagined_reward",
        "actor_std",
        "model_grad_norm",
        "actor_grad_norm",
        "value_grad_norm",
        "wall_s",
    ];
    fn cells(&self) -> Vec<String> {
        let m = &self.metrics;
        let mut v = vec![self.env_step.to_string(), m.train_step.to_string()];
        for x in [
            m.model_loss,
            m.image_log_lik,
            m.reward_log_lik,
            m.kl,
            m.actor_loss,
            m.value_loss,
            m.imagined_reward,
            m.actor_std,
            m.grad_norms[0],
            m.grad_norms[1],
            m.grad_norms[2],
        ] {
            v.push(x.to_string());
        }
        v.push(format!("{:.3}", self.wall_s));
        v
    }
    /// `at` counts training steps here, not env steps: a stop request can
    /// checkpoint in the middle of a round, whose steps all log the same env
    /// step, so the rows kept are those of the steps the checkpoint has done.
    fn keep_on_resume(cells: &[&str], at: u64) -> Option<bool> {
        let step = cells.get(1)?.parse::<u64>().ok()?;
        Some(step < at)
    }
}

/// Appends rows of one type to a CSV file, writing the header when the file is new.
pub struct CsvWriter<R: CsvRow> {
    out: BufWriter<File>,
    path: PathBuf,
    _row: std::marker::PhantomData<R>,
}

impl<R: CsvRow> CsvWriter<R> {
    /// Open `path` for appending. An existing file must have the same header;
    /// with `resume_at = Some(at)`, rows logged after a checkpoint taken at
    /// `at` (an env step, or the row type's own count) are dropped first (see
    /// [`CsvRow::keep_on_resume`]).
    pub fn open(path: &Path, resume_at: Option<u64>) -> Result<Self> {
        let header = R::HEADER.join(",");
        if path.exists() {
            let text = crate::text_file::read_text(path, crate::text_file::CSV_LIMIT)?;
            let mut rdr = reader(&text);
            let first = header_line(&mut rdr, path)?;
            let first = first.as_str();
            // an older header: map each column to its place in today's
            let remap: Option<Vec<Option<usize>>> = if first == header {
                None
            } else if let Some(old) = R::older_headers()
                .into_iter()
                .find(|h| h.join(",") == first)
            {
                Some(
                    R::HEADER
                        .iter()
                        .map(|name| old.iter().position(|o| o == name))
                        .collect(),
                )
            } else {
                bail!(
                    "{} has an unexpected header (expected `{header}`); move it away or pick another run folder",
                    path.display()
                );
            };
            if resume_at.is_some() || remap.is_some() {
                let mut kept = String::new();
                kept.push_str(&header);
                kept.push('\n');
                for r in rdr.records() {
                    let (line, rec) = located(r, path)?;
                    let Some(old_cells) = cells(&rec) else {
                        continue;
                    };
                    let l = old_cells.join(",");
                    let cells: Vec<&str> = match &remap {
                        None => old_cells,
                        Some(map) => map
                            .iter()
                            .map(|i| i.and_then(|i| old_cells.get(i).copied()).unwrap_or(""))
                            .collect(),
                    };
                    let keep = match resume_at {
                        None => true,
                        // a row whose step cannot be read is neither kept nor
                        // dropped silently: the file stays as it is
                        Some(at) => R::keep_on_resume(&cells, at).with_context(|| {
                            format!(
                                "{} line {line}: no readable step in `{l}`, so it is unclear whether the row precedes the checkpoint; fix or remove that line (the file was not changed)",
                                path.display(),
                            )
                        })?,
                    };
                    if keep {
                        kept.push_str(&cells.join(","));
                        kept.push('\n');
                    }
                }
                crate::atomic_file::write(path, kept)?;
            }
        } else {
            crate::atomic_file::write(path, format!("{header}\n"))?;
        }
        let f = OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        Ok(Self {
            out: BufWriter::new(f),
            path: path.to_path_buf(),
            _row: std::marker::PhantomData,
        })
    }

    /// Append one row and flush it (runs may be killed at any time).
    pub fn write(&mut self, row: &R) -> Result<()> {
        writeln!(self.out, "{}", row.cells().join(","))
            .and_then(|_| self.out.flush())
            .with_context(|| format!("cannot write to {}", self.path.display()))
    }
}

/// The metrics of `update` rows in `train.csv` that `plot --train-metrics` can
/// draw: the columns from `critic_loss` to `sigma_abs_mean`.
pub const UPDATE_METRICS: &[&str] = {
    let h = TrainRow::HEADER;
    match h {
        [_kind, _step, _ep, _ret, _len, _sps, _update, metrics @ .., _wall] => metrics,
        _ => &[],
    }
};

/// The columns of a train.csv header line (today's layout or an earlier one).
fn train_header(first: &str, path: &Path) -> Result<Vec<String>> {
    let known = first == TrainRow::HEADER.join(",")
        || TrainRow::older_headers()
            .iter()
            .any(|h| h.join(",") == first);
    if !known {
        bail!("{} does not start with a train.csv header", path.display());
    }
    Ok(first.split(',').map(str::to_string).collect())
}

/// `(env_step, value)` of every `update` row of a `train.csv` (today's layout
/// or an earlier one) whose `metric` cell is not empty.
pub fn read_update_metric(path: &Path, metric: &str) -> Result<Vec<(u64, f64)>> {
    if !UPDATE_METRICS.contains(&metric) {
        bail!(
            "`{metric}` is not an update metric of train.csv; use one of {}",
            UPDATE_METRICS.join(", ")
        );
    }
    let text = crate::text_file::read_text(path, crate::text_file::CSV_LIMIT)?;
    let mut rdr = reader(&text);
    let header = train_header(&header_line(&mut rdr, path)?, path)?;
    let Some(col) = header.iter().position(|h| h == metric) else {
        // an earlier layout without this column: nothing logged
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for r in rdr.records() {
        let (line, rec) = located(r, path)?;
        let Some(c) = cells(&rec) else { continue };
        if c.first() != Some(&"update") {
            continue;
        }
        let bad = || format!("{}:{line}: malformed row `{}`", path.display(), c.join(","));
        if c.len() != header.len() {
            bail!(bad());
        }
        if c[col].is_empty() {
            continue;
        }
        out.push((
            c[1].parse().with_context(bad)?,
            c[col].parse().with_context(bad)?,
        ));
    }
    Ok(out)
}

/// `(env_step, episode_return, agent_steps_per_sec)` of every `episode` row of
/// a `train.csv` (today's layout or an earlier one).
pub fn read_episodes(path: &Path) -> Result<Vec<(u64, f64, f64)>> {
    let text = crate::text_file::read_text(path, crate::text_file::CSV_LIMIT)?;
    let mut rdr = reader(&text);
    let header = train_header(&header_line(&mut rdr, path)?, path)?;
    let col = |name: &str| header.iter().position(|h| h == name).unwrap_or(0);
    let (ret, sps) = (col("episode_return"), col("agent_steps_per_sec"));
    let mut out = Vec::new();
    for r in rdr.records() {
        let (line, rec) = located(r, path)?;
        let Some(c) = cells(&rec) else { continue };
        if c.first() != Some(&"episode") {
            continue;
        }
        let bad = || format!("{}:{line}: malformed row `{}`", path.display(), c.join(","));
        if c.len() != header.len() {
            bail!(bad());
        }
        out.push((
            c[1].parse().with_context(bad)?,
            c[ret].parse().with_context(bad)?,
            c[sps].parse().with_context(bad)?,
        ));
    }
    Ok(out)
}

/// Read an `eval.csv`.
pub fn read_eval(path: &Path) -> Result<Vec<EvalRow>> {
    let text = crate::text_file::read_text(path, crate::text_file::CSV_LIMIT)?;
    let mut rdr = reader(&text);
    let header = EvalRow::HEADER.join(",");
    if header_line(&mut rdr, path)? != header {
        bail!("{} does not start with `{header}`", path.display());
    }
    let mut rows = Vec::new();
    for r in rdr.records() {
        let (line, rec) = located(r, path)?;
        let Some(c) = cells(&rec) else { continue };
        let bad = || format!("{}:{line}: malformed row `{}`", path.display(), c.join(","));
        if c.len() != 4 {
            bail!(bad());
        }
        rows.push(EvalRow {
            env_step: c[0].parse().with_context(bad)?,
            mean_return: c[1].parse().with_context(bad)?,
            std_return: c[2].parse().with_context(bad)?,
            episodes: c[3].parse().with_context(bad)?,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file a spreadsheet re-saved (quoted cells, CRLF line ends, a blank
    /// line) reads as the one written; a bad row still names its line.
    #[test]
    fn quoted_cells_and_crlf_lines_read_like_plain_ones() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("eval.csv");
        std::fs::write(
            &p,
            "env_step,mean_return,std_return,episodes\r\n\"0\",\"12.5\",0,10\r\n\r\n5000,\"250.25\",\"3.5\",10\r\n",
        )
        .unwrap();
        let rows = read_eval(&p).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            (rows[1].env_step, rows[1].mean_return, rows[1].std_return),
            (5000, 250.25, 3.5)
        );
        std::fs::write(
            &p,
            "env_step,mean_return,std_return,episodes\n0,1,0,10\n5000,\"1,5\",0,10\n",
        )
        .unwrap();
        let e = read_eval(&p).unwrap_err().to_string();
        assert!(e.contains("eval.csv:3: malformed row"), "{e}");
    }

    #[test]
    fn update_metrics_are_the_metric_columns() {
        assert_eq!(UPDATE_METRICS.first(), Some(&"critic_loss"));
        assert_eq!(UPDATE_METRICS.last(), Some(&"sigma_abs_mean"));
        assert_eq!(UPDATE_METRICS.len(), 8);
    }

    #[test]
    fn update_metrics_read_back_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("train.csv");
        let mut w = CsvWriter::<TrainRow>::open(&p, None).unwrap();
        for (step, alpha) in [(800u64, Some(0.1f32)), (1600, None), (2400, Some(0.05))] {
            w.write(&TrainRow {
                kind: Some(TrainRowKind::Update),
                env_step: step,
                alpha,
                ..TrainRow::default()
            })
            .unwrap();
        }
        w.write(&TrainRow {
            kind: Some(TrainRowKind::Episode),
            env_step: 3000,
            episode_return: Some(1.0),
            ..TrainRow::default()
        })
        .unwrap();
        drop(w);
        let got = read_update_metric(&p, "alpha").unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0, 800);
        assert!((got[1].1 - 0.05).abs() < 1e-7);
        assert!(read_update_metric(&p, "sigma_abs_mean").unwrap().is_empty());
        let err = read_update_metric(&p, "episode_return")
            .unwrap_err()
            .to_string();
        assert!(err.contains("not an update metric"), "{err}");
        std::fs::write(&p, format!("{}\nupdate,12,x\n", TrainRow::HEADER.join(","))).unwrap();
        let err = read_update_metric(&p, "alpha").unwrap_err().to_string();
        assert!(err.contains("train.csv:2"), "{err}");
    }

    #[test]
    fn an_older_train_csv_is_rewritten_with_the_new_column_empty() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("train.csv");
        let old = TrainRow::older_headers()[0].join(",");
        assert!(!old.contains("sigma_abs_mean") && old.ends_with("entropy,wall_s"));
        std::fs::write(
            &p,
            format!(
                "{old}\nepisode,1000,0,12.5,125,9.000,,,,,,,,,3.000\nupdate,2000,,,,,100,0.5,1,2,3,4,0.1,-1,9.000\n"
            ),
        )
        .unwrap();
        let mut w = CsvWriter::<TrainRow>::open(&p, Some(1500)).unwrap();
        w.write(&TrainRow {
            kind: Some(TrainRowKind::Update),
            env_step: 1600,
            update: Some(60),
            sigma_abs_mean: Some(0.25),
            ..TrainRow::default()
        })
        .unwrap();
        drop(w);
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], TrainRow::HEADER.join(","));
        // the old episode row, its cells under the same names, σ empty; the
        // update row after the checkpoint dropped; the new row with σ
        assert_eq!(lines[1], "episode,1000,0,12.5,125,9.000,,,,,,,,,,3.000");
        assert_eq!(lines.len(), 3, "{text}");
        assert!(
            lines[2].starts_with("update,1600,") && lines[2].contains(",0.25,"),
            "{text}"
        );
    }

    #[test]
    fn eval_rows_round_trip_and_resume_truncates() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("eval.csv");
        let mut w = CsvWriter::<EvalRow>::open(&p, None).unwrap();
        for s in [100u64, 200, 300] {
            w.write(&EvalRow {
                env_step: s,
                mean_return: s as f64 / 2.0,
                std_return: 1.5,
                episodes: 2,
            })
            .unwrap();
        }
        drop(w);
        assert!(std::fs::read_to_string(&p)
            .unwrap()
            .starts_with("env_step,mean_return,std_return,episodes\n100,50,1.5,2\n"));
        let w = CsvWriter::<EvalRow>::open(&p, Some(300)).unwrap();
        drop(w);
        let rows = read_eval(&p).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.env_step).collect::<Vec<_>>(),
            vec![100, 200]
        );
        assert_eq!(rows[1].mean_return, 100.0);
    }

    #[test]
    fn train_rows_keep_episodes_at_the_checkpoint_step() {
        let keep = |kind: &str, step: u64| {
            let step = step.to_string();
            TrainRow::keep_on_resume(&[kind, step.as_str()], 1000).unwrap()
        };
        assert!(keep("episode", 1000));
        assert!(!keep("episode", 1008));
        assert!(keep("update", 992));
        assert!(!keep("update", 1000));
        assert_eq!(TrainRow::keep_on_resume(&["update", "x"], 1000), None);
        assert_eq!(TrainRow::keep_on_resume(&["update"], 1000), None);
    }

    #[test]
    fn dreamer_rows_are_kept_by_training_step_not_env_step() {
        // a checkpoint inside the round at env step 5000 after its first 3
        // steps: training steps 0..=102 are done, so rows 100-102 (logged at
        // env step 5000) stay and row 103 (also at 5000) goes
        let keep = |env_step: &str, train_step: &str| {
            DreamerStepRow::keep_on_resume(&[env_step, train_step, "1.0"], 103).unwrap()
        };
        assert!(keep("4000", "99"));
        assert!(keep("5000", "102"));
        assert!(!keep("5000", "103"));
        assert!(!keep("6000", "200"));
        assert_eq!(DreamerStepRow::keep_on_resume(&["5000", "x"], 103), None);
        assert_eq!(DreamerStepRow::keep_on_resume(&["5000"], 103), None);
    }

    #[test]
    fn a_row_without_a_readable_step_stops_a_resume_and_changes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("eval.csv");
        let text =
            "env_step,mean_return,std_return,episodes\n100,1.5,0,10\noops,2,0,10\n300,3,0,10\n";
        std::fs::write(&p, text).unwrap();
        let e = CsvWriter::<EvalRow>::open(&p, Some(200))
            .err()
            .expect("an unreadable step is an error")
            .to_string();
        assert!(e.contains("eval.csv line 3") && e.contains("oops"), "{e}");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), text);
        // without a resume nothing is rewritten, so nothing is refused
        assert!(CsvWriter::<EvalRow>::open(&p, None).is_ok());
    }

    #[test]
    fn wrong_header_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("eval.csv");
        std::fs::write(&p, "a,b\n").unwrap();
        assert!(CsvWriter::<EvalRow>::open(&p, None).is_err());
        assert!(read_eval(&p).is_err());
    }

    /// Every truncation and 512 random corruptions of an eval.csv and of a
    /// train.csv, through every reader `plot` uses and through the resume
    /// rewrite of `CsvWriter::open`: rows or an error naming the file, never
    /// a panic.
    #[test]
    fn truncated_and_corrupted_csv_files_are_errors_not_panics() {
        use crate::mutation::mutate;
        let dir = tempfile::tempdir().unwrap();
        let eval = dir.path().join("eval.csv");
        let mut w = CsvWriter::<EvalRow>::open(&eval, None).unwrap();
        for s in 0..6u64 {
            w.write(&EvalRow {
                env_step: s * 10_000,
                mean_return: s as f64 * 101.25 - 3.5,
                std_return: 12.75,
                episodes: 10,
            })
            .unwrap();
        }
        drop(w);
        let train = dir.path().join("train.csv");
        let mut w = CsvWriter::<TrainRow>::open(&train, None).unwrap();
        for s in 0..4u64 {
            w.write(&TrainRow {
                kind: Some(TrainRowKind::Episode),
                env_step: s * 1000,
                episode: Some(s),
                episode_return: Some(s as f64 * 7.5),
                episode_length: Some(1000),
                agent_steps_per_sec: Some(123.5),
                wall_s: s as f64,
                ..TrainRow::default()
            })
            .unwrap();
            w.write(&TrainRow {
                kind: Some(TrainRowKind::Update),
                env_step: s * 1000 + 500,
                update: Some(s * 10),
                critic_loss: Some(0.5),
                q1_mean: Some(1.5),
                target_q_mean: Some(1.25),
                actor_loss: Some(-2.0),
                alpha_loss: Some(0.125),
                alpha: Some(0.1),
                entropy: Some(-1.0),
                sigma_abs_mean: Some(0.75),
                wall_s: s as f64 + 0.5,
                ..TrainRow::default()
            })
            .unwrap();
        }
        drop(w);
        let good_eval = std::fs::read(&eval).unwrap();
        let good_train = std::fs::read(&train).unwrap();
        let e = mutate(&eval, &good_eval, 512, false, |p| {
            read_eval(p)?;
            // a resumed run rewrites the file it reads
            CsvWriter::<EvalRow>::open(p, Some(25_000)).map(drop)
        });
        let t = mutate(&train, &good_train, 512, false, |p| {
            read_episodes(p)?;
            for m in UPDATE_METRICS {
                read_update_metric(p, m)?;
            }
            CsvWriter::<TrainRow>::open(p, Some(2500)).map(drop)
        });
        assert!(e.total() > 600 && t.total() > 1000, "{e:?} {t:?}");
        // the unchanged files still read
        std::fs::write(&eval, &good_eval).unwrap();
        assert_eq!(read_eval(&eval).unwrap().len(), 6);
    }
}
