//! One cell of a grid file, as one Slurm array task runs it (`sweep --grid
//! FILE --cell I`): a finished run is left alone, an unfinished one resumed
//! from its checkpoint, a missing one started with the cell's configuration
//! (a SAC or a Dreamer run).
//! The run holds its folder's lock. SIGTERM or SIGINT: checkpoint and exit 75;
//! SIGUSR1 (the time limit is near): the same, then `scontrol requeue` of
//! this job. A failure is recorded in `cells/<I>.failed` for `--status`.

use super::grid_file::GridFile;
use crate::commands::grid::{plan, JobConfig, Plan};
use crate::commands::train::{self, Fresh, TrainArgs};
use crate::device::DeviceChoice;
use crate::signals::{CellSignals, Interrupted};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The folder of failure records inside the runs folder.
pub const FAILED_DIR: &str = "cells";

/// The failure record of cell `index`.
pub fn failed_file(root: &Path, index: usize) -> PathBuf {
    root.join(FAILED_DIR).join(format!("{index}.failed"))
}

/// Run cell `index` of the grid file `grid_path`.
pub fn run(grid_path: &Path, index: usize, device: DeviceChoice) -> Result<()> {
    let device = device.open()?;
    let grid = GridFile::read(grid_path)?;
    let n = grid.cells.len();
    let Some(cell) = grid.cells.get(index) else {
        bail!(
            "cell {index} is out of range: {} has {n} cells (0 to {})",
            grid_path.display(),
            n.saturating_sub(1)
        );
    };
    let root = grid_path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    threads_from_slurm()?;
    let signals = CellSignals::install()?;
    let record = failed_file(root, index);
    if record.exists() {
        std::fs::remove_file(&record)
            .with_context(|| format!("cannot remove {}", record.display()))?;
    }
    let result = match plan(root, &format!("{}__", cell.name)) {
        Plan::Skip(dir) => {
            tracing::info!(
                "cell {index} ({}) is finished: {}",
                cell.name,
                dir.display()
            );
            Ok(())
        }
        Plan::Resume(dir) => {
            tracing::info!("cell {index}: resuming {}", dir.display());
            match &cell.config {
                JobConfig::Sac(_) => {
                    let args = TrainArgs {
                        resume: Some(dir.clone()),
                        ..TrainArgs::default()
                    };
                    train::resume(&args, &dir, &device, signals.stop.clone())
                }
                JobConfig::Dreamer(_) => {
                    crate::commands::dreamer::resume(&dir, None, &device, signals.stop.clone())
                }
            }
        }
        Plan::Start(reuse) => {
            let restart_attempt = reuse.is_some();
            let dir = reuse.unwrap_or_else(|| root.join(&cell.run_dir));
            tracing::info!("cell {index}: starting {}", dir.display());
            match &cell.config {
                JobConfig::Sac(c) => {
                    let how = Fresh {
                        stop_after: None,
                        restart_attempt,
                    };
                    train::fresh(c, &dir, &device, how, signals.stop.clone())
                }
                JobConfig::Dreamer(c) => crate::commands::dreamer::fresh(
                    c,
                    &dir,
                    &device,
                    restart_attempt,
                    signals.stop.clone(),
                ),
            }
        }
    };
    match result {
        Ok(()) => Ok(()),
        Err(e) if e.downcast_ref::<Interrupted>().is_some() => {
            if signals.requeue_asked() {
                requeue();
            }
            Err(e)
        }
        Err(e) => {
            record_failure(&record, &format!("{e:#}"));
            Err(e)
        }
    }
}

/// `RAYON_NUM_THREADS` from `SLURM_CPUS_PER_TASK` when only the latter is set.
fn threads_from_slurm() -> Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return Ok(());
    }
    let Some(n) = std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
    else {
        return Ok(());
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .context("cannot set up the worker threads")
}

/// Ask Slurm to requeue this job (the cell checkpointed; the next instance
/// resumes). Slurm ends every process of a job it requeues, `scontrol`
/// included, so `scontrol` stopped by a signal is the expected outcome.
fn requeue() {
    let Ok(job) = std::env::var("SLURM_JOB_ID") else {
        tracing::warn!("SIGUSR1 outside a Slurm job: nothing to requeue");
        return;
    };
    tracing::info!("requeueing Slurm job {job}");
    match Command::new("scontrol").args(["requeue", &job]).output() {
        Ok(o) if o.status.success() => tracing::info!("requeued Slurm job {job}"),
        Ok(o) if o.status.code().is_none() => {
            tracing::info!("Slurm ended this instance of job {job} to requeue it")
        }
        Ok(o) => tracing::error!(
            "`scontrol requeue {job}` failed ({}): {}; submit the grid's slurm.sh again to continue",
            o.status,
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => tracing::error!(
            "cannot run `scontrol requeue {job}`: {e}; submit the grid's slurm.sh again to continue"
        ),
    }
}

/// Write the failure record (best effort: the error itself is returned anyway).
fn record_failure(path: &Path, message: &str) {
    let text = format!(
        "{} UTC on {}: {}\n",
        crate::run_dir::timestamp(),
        crate::run_lock::host_name(),
        message.replace('\n', " | ")
    );
    let write = || -> Result<()> {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p)?;
        }
        Ok(rlatte_sac::fileio::atomic_write(path, |w| {
            std::io::Write::write_all(w, text.as_bytes())
        })?)
    };
    if let Err(e) = write() {
        tracing::warn!("cannot write {}: {e:#}", path.display());
    }
}
