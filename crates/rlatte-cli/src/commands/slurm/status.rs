//! `sweep --status DIR`: every cell of the grid in DIR as done, started (with
//! its checkpoint's env step and who holds its folder), not started, or
//! failed (with the failure's last line and the cell's log).

use super::cell::failed_file;
use super::grid_file::{self, GridFile};
use crate::commands::grid::{plan, Plan};
use crate::run_dir::files;
use crate::run_lock::{read_owner, LOCK_FILE};
use anyhow::Result;
use std::path::Path;

/// What a cell is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CellState {
    /// Finished at this env step.
    Done(u64),
    /// Has a checkpoint at this env step; `holder` is the lock's owner, if any.
    Started {
        /// Env steps at the latest checkpoint.
        env_step: u64,
        /// Who holds its folder (running, or died without removing the lock).
        holder: Option<String>,
    },
    /// No checkpoint yet; `holder` as above.
    NotStarted {
        /// Who holds its folder.
        holder: Option<String>,
    },
    /// The last attempt failed with this message.
    Failed(String),
}

impl std::fmt::Display for CellState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let held = |h: &Option<String>| match h {
            Some(o) => format!("; held by {o}"),
            None => String::new(),
        };
        match self {
            CellState::Done(s) => write!(f, "done ({s} env steps)"),
            CellState::Started { env_step, holder } => {
                write!(
                    f,
                    "started (checkpoint at env step {env_step}{})",
                    held(holder)
                )
            }
            CellState::NotStarted { holder: None } => write!(f, "not started"),
            CellState::NotStarted { holder } => write!(f, "not started{}", held(holder)),
            CellState::Failed(m) => write!(f, "failed: {m}"),
        }
    }
}

/// The state of cell `index` of `grid` in the runs folder `root`.
pub fn cell_state(root: &Path, grid: &GridFile, index: usize) -> CellState {
    let cell = &grid.cells[index];
    let holder = |dir: &Path| {
        let lock = dir.join(LOCK_FILE);
        lock.exists().then(|| match read_owner(&lock) {
            Ok(o) => o.to_string(),
            Err(e) => format!("an unreadable lock ({e})"),
        })
    };
    let p = plan(root, &format!("{}__", cell.name));
    if let Plan::Skip(dir) = &p {
        let steps = std::fs::read_to_string(dir.join(files::DONE))
            .ok()
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(0);
        return CellState::Done(steps);
    }
    if let Ok(text) = std::fs::read_to_string(failed_file(root, index)) {
        let last = text
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("");
        return CellState::Failed(last.trim().to_string());
    }
    match p {
        Plan::Skip(_) => unreachable!("handled above"),
        Plan::Resume(dir) => {
            let agent_steps = std::fs::read_to_string(dir.join(files::CHECKPOINTS).join("latest"))
                .ok()
                .and_then(|n| {
                    n.trim()
                        .strip_prefix("step-")
                        .and_then(|s| s.parse::<u64>().ok())
                })
                .unwrap_or(0);
            CellState::Started {
                env_step: agent_steps.saturating_mul(cell.config.train.action_repeat),
                holder: holder(&dir),
            }
        }
        Plan::Start(dir) => CellState::NotStarted {
            holder: dir.as_deref().and_then(holder),
        },
    }
}

/// Print the table for the runs folder `root`.
pub fn run(root: &Path) -> Result<()> {
    let grid = GridFile::read(&root.join(grid_file::FILE_NAME))?;
    let (mut done, mut started, mut fresh, mut failed) = (0, 0, 0, 0);
    let width = grid.cells.iter().map(|c| c.name.len()).max().unwrap_or(4);
    println!("{:>4}  {:<width$}  state", "cell", "run");
    for (i, cell) in grid.cells.iter().enumerate() {
        let s = cell_state(root, &grid, i);
        match s {
            CellState::Done(_) => done += 1,
            CellState::Started { .. } => started += 1,
            CellState::NotStarted { .. } => fresh += 1,
            CellState::Failed(_) => failed += 1,
        }
        let log = root.join("logs").join(format!("cell-{i}.log"));
        let hint = if matches!(s, CellState::Failed(_)) && log.exists() {
            format!(" (log: {})", log.display())
        } else {
            String::new()
        };
        println!("{i:>4}  {:<width$}  {s}{hint}", cell.name);
    }
    println!(
        "{} cells: {done} done, {started} started, {fresh} not started, {failed} failed",
        grid.cells.len()
    );
    Ok(())
}
