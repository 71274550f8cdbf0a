//! The paper's Figure 4 from `rlatte bc` output folders: one folder per
//! architecture (`<dir>/summary.json` and `<dir>/lr<lr>_seed<seed>/bc.csv`),
//! one line per architecture, mean ± standard deviation over the seeds of the
//! selected learning rate, in three panels (validation NLL, validation action
//! MSE, environment return of the cloned policy, each against the epoch), plus
//! a table of the final values as Markdown and CSV next to the figure. The
//! files are read through [`crate::bc_files`].

use crate::bc_files::{read_bc_csv, same_lr, BcRow, BcSummary, BC_CSV, SUMMARY_JSON};
use crate::plot::{draw_figure, point, LegendCorner, Panel, Point};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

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

/// `mean ± std` with four significant digits of the mean.
fn pm(p: &Point) -> String {
    if !p.mean.is_finite() {
        return format!("{} ± {}", p.mean, p.std);
    }
    let mag = if p.mean == 0.0 {
        0
    } else {
        p.mean.abs().log10().floor() as i64
    };
    let d = (3 - mag).clamp(0, 8) as usize;
    format!("{:.d$} ± {:.d$}", p.mean, p.std)
}

fn epochs_cell(s: &BcStudy) -> String {
    match s.final_epochs() {
        (lo, hi) if lo == hi => lo.to_string(),
        (lo, hi) => format!("{lo}–{hi}"),
    }
}

/// The final-value table as Markdown: one row per architecture, the Figure 4
/// metrics as `mean ± std` over seeds (population std).
pub fn markdown_table(studies: &[BcStudy]) -> String {
    let mut s = String::from("| architecture | lr | seeds | epochs |");
    for m in BcMetric::FIGURE {
        let _ = write!(s, " final {} |", m.title());
    }
    s.push_str("\n| --- | --- | --- | --- |");
    for _ in BcMetric::FIGURE {
        s.push_str(" --- |");
    }
    s.push('\n');
    for st in studies {
        let _ = write!(
            s,
            "| {} | {:e} | {} | {} |",
            st.label,
            st.lr,
            st.seeds.len(),
            epochs_cell(st)
        );
        for m in BcMetric::FIGURE {
            match st.final_value(m) {
                Some(p) => {
                    let _ = write!(s, " {} |", pm(&p));
                }
                None => s.push_str(" – |"),
            }
        }
        s.push('\n');
    }
    s
}

/// The final-value table as CSV (full precision): `label,dir,lr,seeds,
/// first_final_epoch,last_final_epoch`, then `<metric>_mean,<metric>_std,
/// <metric>_epoch` for every metric (empty where never logged).
pub fn csv_table(studies: &[BcStudy]) -> String {
    let mut s = String::from("label,dir,lr,seeds,first_final_epoch,last_final_epoch");
    for m in BcMetric::ALL {
        let c = m.column();
        let _ = write!(s, ",{c}_mean,{c}_std,{c}_epoch");
    }
    s.push('\n');
    let quote = |t: &str| {
        if t.contains([',', '"', '\n']) {
            format!("\"{}\"", t.replace('"', "\"\""))
        } else {
            t.to_string()
        }
    };
    for st in studies {
        let (lo, hi) = st.final_epochs();
        let _ = write!(
            s,
            "{},{},{},{},{lo},{hi}",
            quote(&st.label),
            quote(&st.dir.display().to_string()),
            st.lr,
            st.seeds.len()
        );
        for m in BcMetric::ALL {
            match st.final_value(m) {
                Some(p) => {
                    let _ = write!(s, ",{},{},{}", p.mean, p.std, p.x);
                }
                None => s.push_str(",,,"),
            }
        }
        s.push('\n');
    }
    s
}

/// Files written by [`plot_bc`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BcFigure {
    /// The figure as PNG.
    pub png: PathBuf,
    /// The figure as SVG.
    pub svg: PathBuf,
    /// The final-value table as Markdown.
    pub markdown: PathBuf,
    /// The final-value table as CSV.
    pub csv: PathBuf,
    /// Metrics that no study logged (their panel is left out).
    pub missing: Vec<BcMetric>,
}

/// Draw Figure 4 from loaded studies into `<out stem>.{png,svg}` and write
/// the table to `<out stem>.{md,csv}`.
pub fn plot_bc(studies: &[BcStudy], out: &Path) -> Result<BcFigure> {
    if studies.is_empty() {
        bail!("no bc folders to plot");
    }
    let mut panels = Vec::new();
    let mut missing = Vec::new();
    for m in BcMetric::FIGURE {
        // The untrained actor's NLL (epoch 0) is orders of magnitude above
        // the rest and would flatten every curve: the NLL panel starts at
        // epoch 1 (the table and the CSV keep every epoch).
        let first_epoch = if m == BcMetric::ValNll { 1 } else { 0 };
        let lines: Vec<(String, Vec<Point>)> = studies
            .iter()
            .map(|s| {
                let pts = s
                    .curve(m)
                    .into_iter()
                    .filter(|p| p.x >= first_epoch)
                    .collect();
                (s.label.clone(), pts)
            })
            .filter(|(_, p): &(String, Vec<Point>)| !p.is_empty())
            .collect();
        if lines.is_empty() {
            missing.push(m);
            continue;
        }
        panels.push(Panel {
            title: if first_epoch > 0 {
                format!("{} (from epoch {first_epoch})", m.title())
            } else {
                m.title().to_string()
            },
            x_desc: "epoch".into(),
            y_desc: m.title().to_string(),
            legend: m.legend(),
            references: Vec::new(),
            lines,
        });
    }
    let (png, svg) = draw_figure(&panels, out)?;
    let markdown = out.with_extension("md");
    let csv = out.with_extension("csv");
    std::fs::write(&markdown, markdown_table(studies))
        .with_context(|| format!("cannot write {}", markdown.display()))?;
    std::fs::write(&csv, csv_table(studies))
        .with_context(|| format!("cannot write {}", csv.display()))?;
    Ok(BcFigure {
        png,
        svg,
        markdown,
        csv,
        missing,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "epoch,lr,seed,train_nll,val_nll,val_mse,env_return\n";

    /// Write `<dir>/lr<lr>_seed<seed>/bc.csv` with rows (epoch, val_nll, val_mse, env_return).
    fn run(dir: &Path, lr: f64, seed: u64, rows: &[(u64, f64, f64, Option<f64>)]) {
        let d = dir.join(format!("lr{lr:e}_seed{seed}"));
        std::fs::create_dir_all(&d).unwrap();
        let mut s = HEADER.to_string();
        for (e, nll, mse, ret) in rows {
            let train = if *e == 0 {
                String::new()
            } else {
                format!("{}", nll + 0.5)
            };
            let ret = ret.map(|r| r.to_string()).unwrap_or_default();
            s.push_str(&format!("{e},{lr},{seed},{train},{nll},{mse},{ret}\n"));
        }
        std::fs::write(d.join(BC_CSV), s).unwrap();
    }

    fn summary(dir: &Path, best_lr: f64, arch: &str, aug: &str) {
        let v = serde_json::json!({
            "architecture": arch, "augmentation": aug, "best_lr": best_lr, "epochs": 2,
        });
        std::fs::write(dir.join(SUMMARY_JSON), v.to_string()).unwrap();
    }

    #[test]
    fn best_lr_seeds_are_averaged_epoch_by_epoch() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path().join("pixel32-crop");
        run(
            &d,
            3e-4,
            0,
            &[(0, 2.0, 1.0, None), (1, 1.0, 0.5, Some(100.0))],
        );
        run(
            &d,
            3e-4,
            1,
            &[(0, 4.0, 3.0, None), (1, 3.0, 0.5, Some(300.0))],
        );
        // Another lr that must be ignored.
        run(
            &d,
            1e-3,
            0,
            &[(0, 99.0, 99.0, None), (1, 99.0, 99.0, Some(-5.0))],
        );
        summary(&d, 3e-4, "pixel-32", "crop");
        assert!(is_bc_folder(&d));
        let s = load_bc_folder(&d).unwrap();
        assert_eq!(s.label, "pixel-32 + crop");
        assert_eq!(s.lr, 3e-4);
        assert_eq!(s.seeds.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
        let nll = s.curve(BcMetric::ValNll);
        assert_eq!(nll.len(), 2);
        assert_eq!(
            (nll[0].x, nll[0].mean, nll[0].std, nll[0].n),
            (0, 3.0, 1.0, 2)
        );
        assert_eq!((nll[1].x, nll[1].mean, nll[1].std), (1, 2.0, 1.0));
        let mse = s.curve(BcMetric::ValMse);
        assert_eq!((mse[0].mean, mse[0].std), (2.0, 1.0));
        assert_eq!((mse[1].mean, mse[1].std), (0.5, 0.0));
        // env_return is empty at epoch 0: only epoch 1 has a point.
        let ret = s.curve(BcMetric::EnvReturn);
        assert_eq!(ret.len(), 1);
        assert_eq!((ret[0].x, ret[0].mean, ret[0].std), (1, 200.0, 100.0));
        // Training NLL is empty at epoch 0.
        assert_eq!(s.curve(BcMetric::TrainNll)[0].x, 1);
        let f = s.final_value(BcMetric::ValNll).unwrap();
        assert_eq!((f.x, f.mean, f.std, f.n), (1, 2.0, 1.0, 2));
        assert_eq!(s.final_epochs(), (1, 1));
    }

    #[test]
    fn final_values_take_each_seeds_last_logged_epoch() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path().join("rlatte32");
        // Seed 1 stopped one epoch early; seed 0 evaluated the env at epoch 1 only.
        run(
            &d,
            3e-4,
            0,
            &[
                (0, 5.0, 1.0, None),
                (1, 4.0, 0.8, Some(10.0)),
                (2, 2.0, 0.2, None),
            ],
        );
        run(
            &d,
            3e-4,
            1,
            &[(0, 5.0, 1.0, None), (1, 4.0, 0.4, Some(30.0))],
        );
        // No summary.json, one lr: all runs, labelled by the folder name.
        let s = load_bc_folder(&d).unwrap();
        assert_eq!(s.label, "rlatte32");
        assert_eq!(s.final_epochs(), (1, 2));
        let nll = s.final_value(BcMetric::ValNll).unwrap();
        assert_eq!((nll.x, nll.mean, nll.std), (2, 3.0, 1.0));
        let ret = s.final_value(BcMetric::EnvReturn).unwrap();
        assert_eq!((ret.x, ret.mean, ret.std), (1, 20.0, 10.0));
        let md = markdown_table(std::slice::from_ref(&s));
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(
            lines[0],
            "| architecture | lr | seeds | epochs | final validation NLL | final validation action MSE | final env return |"
        );
        assert_eq!(lines[1], "| --- | --- | --- | --- | --- | --- | --- |");
        assert_eq!(
            lines[2],
            "| rlatte32 | 3e-4 | 2 | 1–2 | 3.000 ± 1.000 | 0.3000 ± 0.1000 | 20.00 ± 10.00 |"
        );
        let csv = csv_table(std::slice::from_ref(&s));
        let rows: Vec<&str> = csv.lines().collect();
        assert!(rows[0]
            .starts_with("label,dir,lr,seeds,first_final_epoch,last_final_epoch,train_nll_mean"));
        let cells: Vec<&str> = rows[1].split(',').collect();
        assert_eq!(cells[0], "rlatte32");
        assert_eq!(&cells[2..6], &["0.0003", "2", "1", "2"]);
        // val_nll mean, std, epoch come after train_nll's three cells.
        assert_eq!(&cells[9..12], &["3", "1", "2"]);
        assert_eq!(&cells[15..18], &["20", "10", "1"]);
    }

    #[test]
    fn several_lrs_without_summary_and_unknown_best_lr_are_refused() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path().join("b");
        run(&d, 3e-4, 0, &[(0, 1.0, 1.0, None)]);
        run(&d, 1e-3, 0, &[(0, 1.0, 1.0, None)]);
        let e = format!("{:#}", load_bc_folder(&d).unwrap_err());
        assert!(e.contains("several learning rates"), "{e}");
        summary(&d, 3e-3, "rlatte-32", "none");
        let e = format!("{:#}", load_bc_folder(&d).unwrap_err());
        assert!(
            e.contains("best_lr 0.003") && e.contains("no run with it"),
            "{e}"
        );
        std::fs::write(d.join(SUMMARY_JSON), "{not json").unwrap();
        let e = format!("{:#}", load_bc_folder(&d).unwrap_err());
        assert!(e.contains("summary.json:1:2: not valid JSON"), "{e}");
        let empty = t.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        assert!(!is_bc_folder(&empty));
        assert!(load_bc_folder(&empty).is_err());
    }

    #[test]
    fn corrupt_rows_name_the_file_and_line() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join(BC_CSV);
        let cases = [
            (
                format!("{HEADER}0,0.0003,0,,1.0,0.5,\n1,0.0003,0,1.2,abc,0.4,\n"),
                ":3:",
                "`abc` is not a number in column `val_nll`",
            ),
            (
                format!("{HEADER}0,0.0003,0,,1.0\n"),
                ":2:",
                "5 cells, expected 7",
            ),
            (
                format!("{HEADER}0,0.0003,0,,1.0,0.5,\n0,0.0003,0,,1.0,0.5,\n"),
                ":3:",
                "epoch 0 appears twice",
            ),
            (
                format!("{HEADER}x,0.0003,0,,1.0,0.5,\n"),
                ":2:",
                "column `epoch`",
            ),
            (
                format!("{HEADER}0,0.0003,0,,1.0,0.5,\n1,0.0003,1,,1.0,0.5,\n"),
                ":3:",
                "differ from the file's first row",
            ),
            ("epoch,lr\n".to_string(), ":1:", "unexpected header"),
            (String::new(), ":1:", "empty file"),
        ];
        for (text, line, what) in cases {
            std::fs::write(&p, &text).unwrap();
            let e = format!("{:#}", read_bc_csv(&p).unwrap_err());
            let want = format!("{}{line}", p.display());
            assert!(e.contains(&want) && e.contains(what), "{text:?}: {e}");
        }
        // Header only: no rows, no error; blank lines are skipped.
        std::fs::write(&p, format!("{HEADER}\n")).unwrap();
        assert!(read_bc_csv(&p).unwrap().is_empty());
    }

    #[test]
    fn colliding_summary_labels_fall_back_to_folder_names() {
        let t = tempfile::tempdir().unwrap();
        let mut studies = Vec::new();
        for name in ["walker-a", "walker-b", "other"] {
            let d = t.path().join(name);
            run(&d, 3e-4, 0, &[(0, 1.0, 1.0, None)]);
            let arch = if name == "other" {
                "pixel-64"
            } else {
                "rlatte-32"
            };
            summary(&d, 3e-4, arch, "none");
            studies.push(load_bc_folder(&d).unwrap());
        }
        dedup_labels(&mut studies);
        let labels: Vec<&str> = studies.iter().map(|s| s.label.as_str()).collect();
        assert_eq!(labels, vec!["walker-a", "walker-b", "pixel-64"]);
    }

    #[test]
    fn figure_and_tables_are_written_and_missing_panels_reported() {
        let t = tempfile::tempdir().unwrap();
        let a = t.path().join("a");
        let b = t.path().join("b");
        run(&a, 3e-4, 0, &[(0, 2.0, 1.0, None), (1, 1.0, 0.5, None)]);
        run(&b, 3e-4, 0, &[(0, 3.0, 2.0, None), (1, 1.5, 0.7, None)]);
        let studies = vec![load_bc_folder(&a).unwrap(), load_bc_folder(&b).unwrap()];
        let f = plot_bc(&studies, &t.path().join("fig/fig4.png")).unwrap();
        // No env evaluations: two panels side by side.
        assert_eq!(f.missing, vec![BcMetric::EnvReturn]);
        let img = image::open(&f.png).unwrap();
        assert_eq!((img.width(), img.height()), (920, 360));
        let svg = std::fs::read_to_string(&f.svg).unwrap();
        assert!(svg.contains("validation NLL") && svg.contains("epoch"));
        let md = std::fs::read_to_string(&f.markdown).unwrap();
        assert_eq!(md.lines().count(), 4);
        assert!(
            md.contains("| a | 3e-4 | 1 | 1 | 1.000 ± 0.000 | 0.5000 ± 0.0000 | – |"),
            "{md}"
        );
        assert_eq!(f.csv, t.path().join("fig/fig4.csv"));
        assert_eq!(std::fs::read_to_string(&f.csv).unwrap().lines().count(), 3);
    }

    /// Every truncation and 512 random corruptions of a bc.csv and of a
    /// summary.json: rows or an error naming the file, never a panic; what
    /// reads is loaded as a folder too. Huge and non-finite values in a
    /// bc.csv still draw (or are refused); a long file is read in linear time.
    #[test]
    fn truncated_corrupted_and_hostile_bc_files_are_errors_not_panics() {
        use crate::mutation::mutate;
        let t = tempfile::tempdir().unwrap();
        let d = t.path().join("pixel32");
        run(
            &d,
            3e-4,
            0,
            &[
                (0, 2.5, 1.25, Some(10.0)),
                (1, 1.5, 0.75, None),
                (2, 1.25, 0.5, Some(120.5)),
            ],
        );
        run(&d, 3e-4, 1, &[(0, 2.0, 1.0, None), (1, 1.0, 0.5, None)]);
        summary(&d, 3e-4, "pixel32", "crop");
        let csv = d.join("lr3e-4_seed0").join(BC_CSV);
        let good_csv = std::fs::read(&csv).unwrap();
        let c = mutate(&csv, &good_csv, 512, false, |p| {
            read_bc_csv(p)?;
            let _ = load_bc_folder(&d);
            Ok(())
        });
        std::fs::write(&csv, &good_csv).unwrap();
        let json = d.join(SUMMARY_JSON);
        let good_json = std::fs::read(&json).unwrap();
        let j = mutate(&json, &good_json, 512, false, |p| {
            BcSummary::read(p)?;
            let _ = load_bc_folder(&d);
            Ok(())
        });
        std::fs::write(&json, &good_json).unwrap();
        assert!(c.total() > 600 && j.total() > 550, "{c:?} {j:?}");

        for (i, cell) in ["inf", "-inf", "NaN", "1e308", "-1e308", "1e-320"]
            .iter()
            .enumerate()
        {
            let e = t.path().join(format!("hostile{i}"));
            let rows = format!("0,3e-4,0,,{cell},{cell},{cell}\n1,3e-4,0,{cell},1,{cell},{cell}\n");
            std::fs::create_dir_all(e.join("lr3e-4_seed0")).unwrap();
            std::fs::write(
                e.join("lr3e-4_seed0").join(BC_CSV),
                format!("{HEADER}{rows}"),
            )
            .unwrap();
            if let Ok(s) = load_bc_folder(&e) {
                let _ = plot_bc(&[s], &t.path().join(format!("fig{i}.png")));
            }
        }
        // 200,000 rows: quadratic duplicate checks would take minutes
        let mut long = HEADER.to_string();
        for e in 0..200_000u64 {
            long.push_str(&format!("{e},3e-4,0,1,1,1,\n"));
        }
        std::fs::write(&csv, long).unwrap();
        assert_eq!(read_bc_csv(&csv).unwrap().len(), 200_000);
    }
}
