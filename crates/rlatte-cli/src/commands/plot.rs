//! `rlatte plot`: learning curves from run folders (PNG and SVG).

use crate::config::load_run_config;
use crate::csv::read_eval;
use crate::plot::{plot, Curve};
use crate::run_dir::files;
use anyhow::{bail, Context, Result};
use std::path::PathBuf;

/// Arguments of `rlatte plot`.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// Run folders (made by `rlatte train`); folders that hold run folders are searched one level down.
    #[arg(required = true, value_name = "RUN_DIRS")]
    runs: Vec<PathBuf>,
    /// Output file; the PNG and the SVG are written next to each other (curves.png, curves.svg).
    #[arg(long, default_value = "curves.png")]
    out: PathBuf,
}

/// Read every run's eval.csv and draw the figure.
pub fn run(args: &PlotArgs) -> Result<()> {
    let mut dirs = Vec::new();
    for d in &args.runs {
        if d.join(files::CONFIG).is_file() {
            dirs.push(d.clone());
        } else if d.is_dir() {
            let mut sub: Vec<PathBuf> = std::fs::read_dir(d)?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.join(files::CONFIG).is_file())
                .collect();
            if sub.is_empty() {
                bail!("{} is neither a run folder nor a folder of runs (no config.ron found)", d.display());
            }
            sub.sort();
            dirs.extend(sub);
        } else {
            bail!("{} does not exist", d.display());
        }
    }
    let mut curves = Vec::new();
    for d in &dirs {
        let cfg = load_run_config(&d.join(files::CONFIG))
            .with_context(|| format!("run folder {}", d.display()))?;
        let rows = read_eval(&d.join(files::EVAL_CSV))?;
        curves.push(Curve {
            task: cfg.env.task.name().to_string(),
            label: cfg.label(),
            rows,
        });
    }
    let (png, svg) = plot(&curves, &args.out)?;
    tracing::info!("wrote {} and {} from {} runs", png.display(), svg.display(), curves.len());
    Ok(())
}
