//! The paper's Figure 4 from `rlatte bc` output folders: one folder per
//! architecture (`<dir>/summary.json` and `<dir>/lr<lr>_seed<seed>/bc.csv`),
//! one line per architecture, mean ± standard deviation over the seeds of the
//! selected learning rate, in three panels (validation NLL, validation action
//! MSE, environment return of the cloned policy, each against the epoch), plus
//! a table of the final values as Markdown and CSV next to the figure. The
//! files are read through [`crate::bc_files`]. This file loads and
//! aggregates the studies; `table.rs` writes the tables, `draw.rs` the
//! figure, `tests.rs` checks them.

use crate::bc_files::{read_bc_csv, same_lr, BcRow, BcSummary, BC_CSV, SUMMARY_JSON};
use crate::plot::{draw_figure, point, LegendCorner, Panel, Point};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

mod draw;
mod table;
#[cfg(test)]
mod tests;

pub use draw::plot_bc;
pub use table::{csv_table, markdown_table};

/// A per-epoch metric of `bc.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum BcMetric {
    /// Mean negative log-likelihood over the training epoch (none at epoch 0).
    TrainNll,
    /// Negative log-likelihood of the expert's actions on the validation split.
    ValNll,
    /// Mean squared error between the cloned (mean) action and the expert's.
    ValMse,
    /// Mean environment return of the cloned policy (only at checkpoints).
    EnvReturn,
}

impl BcMetric {
    /// Every metric, in `bc.csv` column order.
    pub const ALL: [BcMetric; 4] = [
        BcMetric::TrainNll,
        BcMetric::ValNll,
        BcMetric::ValMse,
        BcMetric::EnvReturn,
    ];
    /// The panels of Figure 4, left to right.
    pub const FIGURE: [BcMetric; 3] = [BcMetric::ValNll, BcMetric::ValMse, BcMetric::EnvReturn];

    /// Column name in `bc.csv` (and prefix of the table's CSV columns).
    pub fn column(self) -> &'static str {
        match self {
            BcMetric::TrainNll => "train_nll",
            BcMetric::ValNll => "val_nll",
            BcMetric::ValMse => "val_mse",
            BcMetric::EnvReturn => "env_return",
        }
    }

    /// Human-readable name (panel title, y axis, table heading).
    pub fn title(self) -> &'static str {
        match self {
            BcMetric::TrainNll => "training NLL",
            BcMetric::ValNll => "validation NLL",
            BcMetric::ValMse => "validation action MSE",
            BcMetric::EnvReturn => "env return",
        }
    }

    /// Where the legend goes: losses fall, returns rise.
    fn legend(self) -> LegendCorner {
        match self {
            BcMetric::EnvReturn => LegendCorner::LowerRight,
            _ => LegendCorner::UpperRight,
        }
    }

    /// This metric's value in a row (`None`: not logged at that epoch).
    pub fn of(self, row: &BcRow) -> Option<f64> {
        match self {
            BcMetric::TrainNll => row.train_nll,
            BcMetric::ValNll => Some(row.val_nll),
            BcMetric::ValMse => Some(row.val_mse),
            BcMetric::EnvReturn => row.env_return,
        }
    }
}

/// The seeds of one architecture at its selected learning rate.
#[derive(Debug, Clone)]
pub struct BcStudy {
    /// The bc folder.
    pub dir: PathBuf,
    /// Line label: from summary.json (`<architecture>[ + <augmentation>]`), else the folder name.
    pub label: String,
    /// The learning rate whose seeds are shown.
    pub lr: f64,
    /// Each seed's rows, by seed.
    pub seeds: BTreeMap<u64, Vec<BcRow>>,
}

fn folder_name(dir: &Path) -> String {
    dir.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string())
}

/// Whether `dir` looks like an `rlatte bc` output folder: it holds
/// `summary.json` or a sub-folder with a `bc.csv`.
pub fn is_bc_folder(dir: &Path) -> bool {
    dir.join(SUMMARY_JSON).is_file()
        || std::fs::read_dir(dir)
            .map(|it| it.flatten().any(|e| e.path().join(BC_CSV).is_file()))
            .unwrap_or(false)
}

/// Load one bc folder: every `*/bc.csv`, then keep the seeds of the learning
/// rate named by `summary.json` (without a summary, all runs must share one
/// learning rate). Runs whose `bc.csv` holds only the header are skipped.
pub fn load_bc_folder(dir: &Path) -> Result<BcStudy> {
    let summary_path = dir.join(SUMMARY_JSON);
    let summary = if summary_path.is_file() {
        Some(BcSummary::read(&summary_path)?)
    } else {
        None
    };
    let mut csvs: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .flatten()
        .map(|e| e.path().join(BC_CSV))
        .filter(|p| p.is_file())
        .collect();
    csvs.sort();
    if csvs.is_empty() {
        bail!(
            "{} holds no run with a {BC_CSV} (expected lr<lr>_seed<seed>/{BC_CSV}, as written by `rlatte bc`)",
            dir.display()
        );
    }
    // lr -> seed -> rows, lrs kept in the order found.
    let mut by_lr: Vec<(f64, BTreeMap<u64, Vec<BcRow>>)> = Vec::new();
    for p in &csvs {
        let rows = read_bc_csv(p)?;
        let Some(first) = rows.first() else {
            tracing::warn!("{} has no rows yet; skipped", p.display());
            continue;
        };
        let (lr, seed) = (first.lr, first.seed);
        let slot = match by_lr.iter().position(|(l, _)| same_lr(*l, lr)) {
            Some(i) => &mut by_lr[i].1,
            None => {
                by_lr.push((lr, BTreeMap::new()));
                &mut by_lr.last_mut().expect("just pushed").1
            }
        };
        if slot.insert(seed, rows).is_some() {
            bail!(
                "{}: a second run with lr {lr} seed {seed} in {}",
                p.display(),
                dir.display()
            );
        }
    }
    let lrs = || {
        by_lr
            .iter()
            .map(|(l, _)| l.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let (lr, seeds) = match &summary {
        Some(s) => match by_lr.iter().position(|(l, _)| same_lr(*l, s.best_lr)) {
            Some(i) => by_lr.swap_remove(i),
            None => bail!(
                "{} names best_lr {} but {} has no run with it (found lr {})",
                summary_path.display(),
                s.best_lr,
                dir.display(),
                lrs()
            ),
        },
        None => match by_lr.len() {
            0 => bail!("{}: every {BC_CSV} is empty", dir.display()),
            1 => by_lr.remove(0),
            _ => bail!(
                "{} has runs with several learning rates ({}) but no {SUMMARY_JSON} naming the best",
                dir.display(),
                lrs()
            ),
        },
    };
    let label = summary
        .and_then(|s| s.label())
        .unwrap_or_else(|| folder_name(dir));
    Ok(BcStudy {
        dir: dir.to_path_buf(),
        label,
        lr,
        seeds,
    })
}

/// Give every study a distinct label: where summary labels collide (the same
/// architecture from two datasets), those studies take their folder names.
pub fn dedup_labels(studies: &mut [BcStudy]) {
    let labels: Vec<String> = studies.iter().map(|s| s.label.clone()).collect();
    for s in studies.iter_mut() {
        if labels.iter().filter(|l| **l == s.label).count() > 1 {
            s.label = folder_name(&s.dir);
        }
    }
}

impl BcStudy {
    /// Mean ± std over seeds of `metric`, epoch by epoch (an epoch counts the
    /// seeds that logged the metric there).
    pub fn curve(&self, metric: BcMetric) -> Vec<Point> {
        let mut by_epoch: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for rows in self.seeds.values() {
            for r in rows {
                if let Some(v) = metric.of(r) {
                    by_epoch.entry(r.epoch).or_default().push(v);
                }
            }
        }
        by_epoch.into_iter().map(|(x, v)| point(x, &v)).collect()
    }

    /// Mean ± std over seeds of each seed's last logged value of `metric`
    /// (`x` = the latest epoch among those values); `None` if never logged.
    pub fn final_value(&self, metric: BcMetric) -> Option<Point> {
        let last: Vec<(u64, f64)> = self
            .seeds
            .values()
            .filter_map(|rows| {
                rows.iter()
                    .filter_map(|r| metric.of(r).map(|v| (r.epoch, v)))
                    .max_by_key(|(e, _)| *e)
            })
            .collect();
        let x = last.iter().map(|(e, _)| *e).max()?;
        let v: Vec<f64> = last.iter().map(|(_, v)| *v).collect();
        Some(point(x, &v))
    }

    /// The last epoch of each seed: (smallest, largest).
    pub fn final_epochs(&self) -> (u64, u64) {
        let last = self
            .seeds
            .values()
            .filter_map(|rows| rows.iter().map(|r| r.epoch).max());
        last.fold((u64::MAX, 0), |(lo, hi), e| (lo.min(e), hi.max(e)))
    }
}
