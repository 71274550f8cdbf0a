//! The job-array script `slurm.sh`: one array task per grid cell, each
//! running `rlatte sweep --grid grid.ron --cell $SLURM_ARRAY_TASK_ID` as the
//! batch shell itself (`exec`), so Slurm's signals reach the trainer.

use crate::device::DeviceChoice;
use anyhow::{bail, Result};
use std::path::Path;

/// The script's file name inside the runs folder.
pub const FILE_NAME: &str = "slurm.sh";

/// The `#SBATCH` choices of a grid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sbatch {
    /// `--job-name`.
    pub job_name: String,
    /// `--partition`.
    pub partition: Option<String>,
    /// `--time` (Slurm's formats, e.g. `2-00:00:00`).
    pub time: Option<String>,
    /// `--cpus-per-task`; the trainer uses that many threads.
    pub cpus_per_task: u32,
    /// `--mem`.
    pub mem: Option<String>,
    /// The `%M` of `--array=0-(N-1)%M`: at most this many cells at once.
    pub max_parallel: Option<u32>,
    /// Seconds before the time limit at which SIGUSR1 asks the cell to checkpoint and requeue.
    pub warn_before_s: u32,
    /// More `#SBATCH` lines, verbatim (e.g. `--account=rl`).
    pub extra: Vec<String>,
    /// The device each cell computes on (`--device`, left out for the CPU).
    pub device: DeviceChoice,
}

/// A value that must stay one shell word and one `#SBATCH` token.
fn plain(what: &str, v: &str) -> Result<()> {
    if v.is_empty()
        || v.chars()
            .any(|c| c.is_whitespace() || c == '\'' || c == '%')
    {
        bail!("{what} `{v}` must be non-empty without spaces, quotes or `%` to go into a Slurm script");
    }
    Ok(())
}

/// The script for `cells` cells of the grid file `grid` (absolute), run by
/// the binary `exe` (absolute), logging into `logs` (absolute).
pub fn render(s: &Sbatch, cells: usize, grid: &Path, exe: &Path, logs: &Path) -> Result<String> {
    if cells == 0 {
        bail!("the grid has no cells");
    }
    let grid_s = grid.display().to_string();
    let exe_s = exe.display().to_string();
    let logs_s = logs.display().to_string();
    plain("the runs folder", &logs_s)?;
    plain("the grid file", &grid_s)?;
    plain("the rlatte binary", &exe_s)?;
    plain("--job-name", &s.job_name)?;
    for (what, v) in [
        ("--partition", &s.partition),
        ("--time", &s.time),
        ("--mem", &s.mem),
    ] {
        if let Some(v) = v {
            plain(what, v)?;
        }
    }
    if s.cpus_per_task == 0 {
        bail!("--cpus-per-task must be at least 1");
    }
    if s.max_parallel == Some(0) {
        bail!("--max-parallel must be at least 1");
    }
    for e in &s.extra {
        if e.contains('\n') || !e.trim_start().starts_with('-') {
            bail!("--extra-sbatch `{e}`: give one sbatch option per flag, e.g. --extra-sbatch=--account=rl");
        }
    }
    let mut array = format!("0-{}", cells - 1);
    if let Some(m) = s.max_parallel {
        array.push_str(&format!("%{m}"));
    }
    let mut t = String::new();
    t.push_str("#!/bin/bash\n");
    t.push_str(&format!(
        "# A Slurm job array over the {cells} cells of {grid_s}, written by `rlatte sweep --slurm`.\n\
         # Submit it with `sbatch {}`. Each array task trains one cell: it resumes\n\
         # the cell's run from its checkpoint and does nothing when the run is\n\
         # finished, so submitting this script again runs only what is unfinished.\n\
         # SIGUSR1 {}s before the time limit: checkpoint, requeue, exit 75.\n\
         # SIGTERM (scancel, preemption): checkpoint, exit 75.\n",
        grid.with_file_name(FILE_NAME).display(),
        s.warn_before_s
    ));
    let mut opt = |o: String| t.push_str(&format!("#SBATCH {o}\n"));
    opt(format!("--job-name={}", s.job_name));
    opt(format!("--array={array}"));
    opt("--ntasks=1".into());
    opt(format!("--cpus-per-task={}", s.cpus_per_task));
    if let Some(m) = &s.mem {
        opt(format!("--mem={m}"));
    }
    if let Some(v) = &s.time {
        opt(format!("--time={v}"));
    }
    if let Some(p) = &s.partition {
        opt(format!("--partition={p}"));
    }
    opt("--requeue".into());
    opt(format!("--signal=B:USR1@{}", s.warn_before_s));
    opt("--open-mode=append".into());
    opt(format!("--output={logs_s}/cell-%a.log"));
    for e in &s.extra {
        opt(e.trim().to_string());
    }
    t.push_str("\nexport RAYON_NUM_THREADS=\"${SLURM_CPUS_PER_TASK:-1}\"\n");
    let device = match s.device {
        DeviceChoice::Cpu => String::new(),
        d => format!(" --device {d}"),
    };
    t.push_str(&format!(
        "exec '{exe_s}' sweep --grid '{grid_s}' --cell \"$SLURM_ARRAY_TASK_ID\"{device}\n"
    ));
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sbatch() -> Sbatch {
        Sbatch {
            job_name: "rlatte".into(),
            partition: Some("cpu".into()),
            time: Some("2-00:00:00".into()),
            cpus_per_task: 2,
            mem: Some("16G".into()),
            max_parallel: Some(3),
            warn_before_s: 120,
            extra: vec!["--account=rl".into()],
            device: DeviceChoice::Cpu,
        }
    }

    #[test]
    fn a_gpu_grid_passes_its_device_to_every_cell() {
        let s = Sbatch {
            device: DeviceChoice::Cuda(1),
            ..sbatch()
        };
        let t = render(
            &s,
            2,
            Path::new("/cluster/runs/grid.ron"),
            Path::new("/cluster/bin/rlatte"),
            Path::new("/cluster/runs/logs"),
        )
        .unwrap();
        let exec = "exec '/cluster/bin/rlatte' sweep --grid '/cluster/runs/grid.ron' --cell \"$SLURM_ARRAY_TASK_ID\" --device cuda:1";
        assert!(t.lines().any(|l| l == exec), "missing `{exec}` in\n{t}");
    }

    #[test]
    fn the_script_asks_for_one_task_per_cell() {
        let t = render(
            &sbatch(),
            12,
            Path::new("/cluster/runs/grid.ron"),
            Path::new("/cluster/bin/rlatte"),
            Path::new("/cluster/runs/logs"),
        )
        .unwrap();
        for line in [
            "#SBATCH --array=0-11%3",
            "#SBATCH --cpus-per-task=2",
            "#SBATCH --mem=16G",
            "#SBATCH --time=2-00:00:00",
            "#SBATCH --partition=cpu",
            "#SBATCH --requeue",
            "#SBATCH --signal=B:USR1@120",
            "#SBATCH --output=/cluster/runs/logs/cell-%a.log",
            "#SBATCH --account=rl",
            "exec '/cluster/bin/rlatte' sweep --grid '/cluster/runs/grid.ron' --cell \"$SLURM_ARRAY_TASK_ID\"",
        ] {
            assert!(t.lines().any(|l| l == line), "missing `{line}` in\n{t}");
        }
        // every #SBATCH line comes before the first command (sbatch stops reading there)
        let first_cmd = t.lines().position(|l| l.starts_with("export")).unwrap();
        assert!(t.lines().skip(first_cmd).all(|l| !l.starts_with("#SBATCH")));
    }

    #[test]
    fn unusable_values_are_refused() {
        let p = Path::new("/a/grid.ron");
        let e = render(&sbatch(), 0, p, p, p).unwrap_err().to_string();
        assert!(e.contains("no cells"), "{e}");
        let spaced = Path::new("/my runs/logs");
        let e = render(&sbatch(), 1, p, p, spaced).unwrap_err().to_string();
        assert!(e.contains("without spaces"), "{e}");
        let mut s = sbatch();
        s.extra = vec!["account=rl".into()];
        assert!(render(&s, 1, p, p, p).is_err());
        let mut s = sbatch();
        s.max_parallel = Some(0);
        assert!(render(&s, 1, p, p, p).is_err());
    }
}
