//! `rlatte plot`: learning curves from run folders, or the paper's Figure 4
//! from `rlatte bc` output folders (PNG and SVG; Figure 4 also writes its
//! final-value table as Markdown and CSV). The kind of figure follows from
//! the folders given.

use crate::config::run_identity;
use crate::csv::{read_eval, read_update_metric};
use crate::plot::{
    plot, plot_train_metrics, relabel, table_at, Curve, MetricSeries, Reference, Relabel,
};
use crate::plot_bc::{dedup_labels, is_bc_folder, load_bc_folder, plot_bc};
use crate::run_dir::files;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Arguments of `rlatte plot`.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// Run folders (made by `rlatte train`) for learning curves, or `rlatte bc`
    /// output folders (one per architecture) for Figure 4; folders that hold
    /// such folders are searched one level down. The two kinds cannot be mixed.
    #[arg(required = true, value_name = "DIRS")]
    runs: Vec<PathBuf>,
    /// Output file; the PNG and the SVG are written next to each other (and,
    /// for Figure 4, the table as .md and .csv) [default: curves.png, or
    /// figure4.png for bc folders].
    #[arg(long)]
    out: Option<PathBuf>,
    /// A dashed reference level in the learning-curve panels, `[TASK:]LABEL=VALUE`
    /// (e.g. `cartpole_swingup:DrQ, published (100k)=759`); repeatable.
    #[arg(long, value_name = "[TASK:]LABEL=VALUE")]
    reference: Vec<Reference>,
    /// Also write `<out stem>.md`: every agent's mean ± std over seeds and the
    /// per-seed values at this env step, and the reference levels.
    #[arg(long, value_name = "ENV_STEP")]
    table_at: Option<u64>,
    /// Also draw these update metrics of train.csv (comma-separated: critic_loss,
    /// q1_mean, target_q_mean, actor_loss, alpha_loss, alpha, entropy,
    /// sigma_abs_mean) into `<out stem>_train.png/.svg`, one panel per task and
    /// metric, mean ± std over seeds.
    #[arg(long, value_delimiter = ',', value_name = "METRICS")]
    train_metrics: Vec<String>,
    /// Draw and tabulate the runs labelled FROM (as in run folder names) as
    /// TO, e.g. `rlatte-bf16=R-LAtte` and `rlatte=R-LAtte` to pool an
    /// agent's bf16 and fp32 seeds in one curve; repeatable. Whatever the
    /// labels, two runs of one seed under one label on one task are an
    /// error: pass the folders of the seeds to pool.
    #[arg(long, value_name = "FROM=TO")]
    relabel: Vec<Relabel>,
}

/// The folders found, by kind.
#[derive(Debug, Default, PartialEq)]
struct Found {
    runs: Vec<PathBuf>,
    bc: Vec<PathBuf>,
}

fn is_run_folder(d: &Path) -> bool {
    d.join(files::CONFIG).is_file()
}

/// Sort the given folders into run folders and bc folders (one level down
/// for folders that are neither).
fn find(dirs: &[PathBuf]) -> Result<Found> {
    let mut found = Found::default();
    for d in dirs {
        if is_run_folder(d) {
            found.runs.push(d.clone());
        } else if is_bc_folder(d) {
            found.bc.push(d.clone());
        } else if d.is_dir() {
            let mut sub: Vec<PathBuf> = std::fs::read_dir(d)
                .with_context(|| format!("cannot list {}", d.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            sub.sort();
            let runs: Vec<PathBuf> = sub.iter().filter(|p| is_run_folder(p)).cloned().collect();
            let bc: Vec<PathBuf> = sub.into_iter().filter(|p| is_bc_folder(p)).collect();
            if runs.is_empty() && bc.is_empty() {
                bail!(
                    "{} is neither a run folder (config.ron), nor a bc folder (summary.json, lr*_seed*/bc.csv), nor a folder of either",
                    d.display()
                );
            }
            found.runs.extend(runs);
            found.bc.extend(bc);
        } else {
            bail!("{} does not exist", d.display());
        }
    }
    if !found.runs.is_empty() && !found.bc.is_empty() {
        bail!(
            "cannot mix run folders ({}, ...) and bc folders ({}, ...) in one figure",
            found.runs[0].display(),
            found.bc[0].display()
        );
    }
    Ok(found)
}

/// Read every run's eval.csv (or every bc folder) and draw the figure.
pub fn run(args: &PlotArgs) -> Result<()> {
    if let Some(m) = args
        .train_metrics
        .iter()
        .find(|m| !crate::csv::UPDATE_METRICS.contains(&m.as_str()))
    {
        bail!(
            "--train-metrics: `{m}` is not an update metric of train.csv; use one of {}",
            crate::csv::UPDATE_METRICS.join(", ")
        );
    }
    let found = find(&args.runs)?;
    if !found.bc.is_empty() {
        let out = args
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("figure4.png"));
        let mut studies = Vec::new();
        for d in &found.bc {
            studies.push(load_bc_folder(d).with_context(|| format!("bc folder {}", d.display()))?);
        }
        dedup_labels(&mut studies);
        for s in &studies {
            tracing::info!(
                "{}: {} seeds at lr {:e} from {}",
                s.label,
                s.seeds.len(),
                s.lr,
                s.dir.display()
            );
        }
        let f = plot_bc(&studies, &out)?;
        for m in &f.missing {
            tracing::warn!("no run logged {}; its panel is left out", m.title());
        }
        tracing::info!(
            "wrote {}, {}, {} and {}",
            f.png.display(),
            f.svg.display(),
            f.markdown.display(),
            f.csv.display()
        );
        return Ok(());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("curves.png"));
    let mut curves = Vec::new();
    for d in &found.runs {
        let id = run_identity(&d.join(files::CONFIG))
            .with_context(|| format!("run folder {}", d.display()))?;
        let rows = read_eval(&d.join(files::EVAL_CSV))?;
        curves.push(Curve {
            task: id.task.name().to_string(),
            label: id.label,
            seed: id.seed,
            rows,
        });
    }
    relabel(&mut curves, &found.runs, &args.relabel)?;
    let (png, svg) = plot(&curves, &args.reference, &out)?;
    if !args.train_metrics.is_empty() {
        let mut series = Vec::new();
        for (d, c) in found.runs.iter().zip(&curves) {
            for m in &args.train_metrics {
                series.push(MetricSeries {
                    task: c.task.clone(),
                    metric: m.clone(),
                    label: c.label.clone(),
                    points: read_update_metric(&d.join(files::TRAIN_CSV), m)?,
                });
            }
        }
        let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let train_out = out.with_file_name(format!("{stem}_train.png"));
        let (tp, ts) = plot_train_metrics(series, &train_out)?;
        tracing::info!("wrote {} and {}", tp.display(), ts.display());
    }
    if let Some(step) = args.table_at {
        let md = out.with_extension("md");
        crate::atomic_file::write(&md, table_at(&curves, &args.reference, step))?;
        tracing::info!("wrote {}", md.display());
    }
    tracing::info!(
        "wrote {} and {} from {} runs",
        png.display(),
        svg.display(),
        curves.len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folders_are_sorted_by_kind_and_not_mixed() {
        let t = tempfile::tempdir().unwrap();
        let root = t.path();
        let run = root.join("runs/r1");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join(files::CONFIG), "()").unwrap();
        let bc = root.join("bc/rlatte32");
        std::fs::create_dir_all(bc.join("lr3e-4_seed0")).unwrap();
        std::fs::write(bc.join("lr3e-4_seed0/bc.csv"), "").unwrap();
        let bc2 = root.join("bc/pixel32");
        std::fs::create_dir_all(&bc2).unwrap();
        std::fs::write(bc2.join("summary.json"), "{}").unwrap();
        // A folder of bc folders, searched one level down, sorted.
        let f = find(&[root.join("bc")]).unwrap();
        assert_eq!(f.bc, vec![bc2.clone(), bc.clone()]);
        assert!(f.runs.is_empty());
        let f = find(std::slice::from_ref(&run)).unwrap();
        assert_eq!(f.runs, vec![run.clone()]);
        let e = find(&[run, bc]).unwrap_err().to_string();
        assert!(e.contains("cannot mix"), "{e}");
        let e = find(&[root.join("nope")]).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        std::fs::create_dir_all(root.join("empty")).unwrap();
        let e = find(&[root.join("empty")]).unwrap_err().to_string();
        assert!(e.contains("neither a run folder"), "{e}");
    }
}
