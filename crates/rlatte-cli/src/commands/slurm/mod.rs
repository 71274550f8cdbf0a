//! Grids on a Slurm cluster: `sweep --slurm` (and `ablate --slurm`) writes
//! the grid file and a job-array script into the runs folder instead of
//! running the grid here, and submits it with `--submit`; each array task
//! runs one cell (`cell.rs`); `sweep --status` reports every cell
//! (`status.rs`). The runs folder must be shared storage: the grid file, the
//! run folders and the logs are read and written from every node.

pub mod cell;
pub mod grid_file;
pub mod script;
pub mod status;

use super::grid::{GridOptions, Job};
use crate::device::DeviceChoice;
use anyhow::{anyhow, bail, Context, Result};
use grid_file::{Cell, GridFile};
use std::path::Path;
use std::process::Command;

/// The flags of `--slurm`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SlurmArgs {
    /// Write the grid as a Slurm job array (grid.ron and slurm.sh in
    /// --runs-root, which must be shared storage) instead of running it here.
    #[arg(long)]
    pub slurm: bool,
    /// Submit the job array with `sbatch` and print its job id.
    #[arg(long, requires = "slurm")]
    pub submit: bool,
    /// Slurm partition.
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// Time limit per array task, in Slurm's format (e.g. 2-00:00:00) [default: the partition's].
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// CPUs per array task; the trainer runs that many threads.
    #[arg(long, requires = "slurm", default_value_t = 1)]
    pub cpus_per_task: u32,
    /// Memory per array task (e.g. 16G) [default: the partition's].
    #[arg(long, requires = "slurm")]
    pub mem: Option<String>,
    /// At most this many cells at once (`--array=...%M`).
    #[arg(long, requires = "slurm")]
    pub max_parallel: Option<u32>,
    /// Seconds before the time limit at which a cell checkpoints and requeues itself.
    #[arg(long, requires = "slurm", default_value_t = 120)]
    pub warn_before: u32,
    /// More sbatch options, one per flag (e.g. --extra-sbatch=--account=rl).
    #[arg(long, requires = "slurm", allow_hyphen_values = true)]
    pub extra_sbatch: Vec<String>,
}

impl SlurmArgs {
    fn sbatch(&self) -> script::Sbatch {
        script::Sbatch {
            job_name: "rlatte".into(),
            partition: self.partition.clone(),
            time: self.time.clone(),
            cpus_per_task: self.cpus_per_task,
            mem: self.mem.clone(),
            max_parallel: self.max_parallel,
            warn_before_s: self.warn_before,
            extra: self.extra_sbatch.clone(),
            device: DeviceChoice::Cpu,
        }
    }
}

/// Write the grid of `jobs` and its job-array script into `opts.runs_root`,
/// and submit it when asked. A grid file already there is kept when it holds
/// the same cells (so re-running the command is harmless), and is an error
/// otherwise.
pub fn write_grid(jobs: &[Job], opts: &GridOptions) -> Result<()> {
    let slurm = &opts.slurm;
    if opts.jobs != 1 {
        bail!("--jobs is for grids run here; with --slurm use --max-parallel");
    }
    // Every cell is resolved before the runs folder is created: a bad
    // configuration leaves nothing behind.
    let created = crate::run_dir::timestamp();
    let mut cells = Vec::with_capacity(jobs.len());
    for job in jobs {
        let config = job.resolve(opts)?;
        let name = format!("{}__{}__s{}", job.task, config.label(), job.seed);
        if cells.iter().any(|c: &Cell| c.name == name) {
            bail!("the grid names `{name}` twice");
        }
        cells.push(Cell {
            run_dir: format!("{name}__{created}"),
            name,
            config,
        });
    }
    std::fs::create_dir_all(&opts.runs_root)
        .with_context(|| format!("cannot create {}", opts.runs_root.display()))?;
    let root = opts
        .runs_root
        .canonicalize()
        .with_context(|| format!("cannot resolve {}", opts.runs_root.display()))?;
    let grid_path = root.join(grid_file::FILE_NAME);
    let mut grid = GridFile {
        format: grid_file::FORMAT.into(),
        version: grid_file::VERSION,
        git_commit: crate::run_dir::git_commit().into(),
        created_utc: created,
        cells,
    };
    if grid_path.exists() {
        let old = GridFile::read(&grid_path)?;
        let same = old.cells.len() == grid.cells.len()
            && old
                .cells
                .iter()
                .zip(&grid.cells)
                .all(|(a, b)| a.name == b.name && a.config == b.config);
        if !same {
            bail!(
                "{} already holds a grid with other cells; use another --runs-root, or remove \
                 it to start a new grid there",
                grid_path.display()
            );
        }
        tracing::info!("{} already holds this grid: kept", grid_path.display());
        grid = old;
    } else {
        atomic_write(&grid_path, &grid.to_ron()?)?;
    }
    let logs = root.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
    let exe = std::env::current_exe()
        .and_then(|p| p.canonicalize())
        .context("cannot find the rlatte binary")?;
    let sbatch = script::Sbatch {
        device: opts.device.device,
        ..slurm.sbatch()
    };
    let text = script::render(&sbatch, grid.cells.len(), &grid_path, &exe, &logs)?;
    let script_path = root.join(script::FILE_NAME);
    atomic_write(&script_path, &text)?;
    make_executable(&script_path)?;
    println!(
        "wrote {} ({} cells) and {}",
        grid_path.display(),
        grid.cells.len(),
        script_path.display()
    );
    println!(
        "the binary {} and {} must be reachable from every compute node",
        exe.display(),
        root.display()
    );
    if slurm.submit {
        let id = submit(&script_path)?;
        println!("submitted job array {id}: follow it with `squeue -j {id}` and `rlatte sweep --status {}`", root.display());
    } else {
        println!("submit with: sbatch {}", script_path.display());
    }
    Ok(())
}

/// `sbatch --parsable SCRIPT`; the job id.
fn submit(script: &Path) -> Result<String> {
    let out = Command::new("sbatch")
        .arg("--parsable")
        .arg(script)
        .output()
        .map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                anyhow!(
                    "no `sbatch` on the PATH: run this on a Slurm login node, or submit {} there",
                    script.display()
                )
            } else {
                anyhow!("cannot run sbatch: {e}")
            }
        })?;
    if !out.status.success() {
        bail!(
            "sbatch {} failed ({}): {}",
            script.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    // `--parsable` prints `<job id>[;<cluster>]`
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch printed no job id: `{}`", text.trim());
    }
    Ok(id)
}

/// Write `text` to `path` atomically (rlatte-sac's temporary file, fsync, rename).
fn atomic_write(path: &Path, text: &str) -> Result<()> {
    rlatte_sac::fileio::atomic_write(path, |w| std::io::Write::write_all(w, text.as_bytes()))
        .with_context(|| format!("cannot write {}", path.display()))
}

fn make_executable(path: &Path) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mut p = std::fs::metadata(path)?.permissions();
    p.set_mode(0o755);
    std::fs::set_permissions(path, p).with_context(|| format!("cannot chmod {}", path.display()))
}
