//! `sweep --status DIR`: every cell of the grid in DIR as done, started (with
//! its checkpoint's env step and who holds its folder), not started, or
//! failed (with the failure's last line and the cell's log).

use super::cell::failed_file;
use super::grid_file::{self, GridFile};
use crate::commands::grid::{plan, JobConfig, Plan};
use crate::run_dir::files;
use crate::run_lock::{read_owner, LOCK_FILE};
use anyhow::Result;
use rlatte_sac::DirCheckpointSink;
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

/// The text of a small status file (a `DONE` marker, a failure record):
/// `None` when missing or unreadable; only its first 64 KiB are read, so a
/// huge file or a link to an endless one cannot stall the table (a failure
/// record is shown by its last line within them).
fn read_small(path: &Path) -> Option<String> {
    use std::io::Read;
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .ok()?
        .take(64 * 1024)
        .read_to_end(&mut bytes)
        .ok()?;
    Some(String::from_utf8_lossy(&bytes).into_owned())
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
        let steps = read_small(&dir.join(files::DONE))
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(0);
        return CellState::Done(steps);
    }
    if let Some(text) = read_small(&failed_file(root, index)) {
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
            // through the checkpoint format's owner (bounded, checked)
            // (SAC's checkpoints are named by agent steps, Dreamer's by env steps)
            let steps = DirCheckpointSink::latest(&dir.join(files::CHECKPOINTS))
                .ok()
                .flatten()
                .and_then(|latest| DirCheckpointSink::agent_steps_of(&latest))
                .unwrap_or(0);
            let env_step = match &cell.config {
                JobConfig::Sac(c) => steps.saturating_mul(c.train.action_repeat),
                JobConfig::Dreamer(_) => steps,
            };
            CellState::Started {
                env_step,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commands::slurm::grid_file::{Cell, FORMAT, VERSION};
    use crate::config::dreamer::DreamerExperiment;

    fn grid() -> GridFile {
        GridFile {
            format: FORMAT.into(),
            version: VERSION,
            git_commit: "abc".into(),
            created_utc: "20261217-000000".into(),
            cells: vec![Cell {
                name: "cartpole_swingup__state__s1".into(),
                run_dir: "cartpole_swingup__state__s1__20261217-000000".into(),
                config: JobConfig::Sac(Box::default()),
            }],
        }
    }

    /// Hostile status files (a `latest` naming a path, one linking to an
    /// endless file, sparse gigabyte `DONE` and failure records) give a
    /// state, never a hang, a panic or an allocation of the file's size.
    #[test]
    fn hostile_status_files_give_a_state_not_a_hang() {
        let root = tempfile::tempdir().unwrap();
        let g = grid();
        let JobConfig::Sac(c) = &g.cells[0].config else {
            unreachable!("a SAC cell")
        };
        let ar = c.train.action_repeat;
        let run = root.path().join(&g.cells[0].run_dir);
        let ck = run.join(files::CHECKPOINTS);
        std::fs::create_dir_all(&ck).unwrap();
        // a run folder is one with a config.ron
        std::fs::write(run.join(files::CONFIG), "()").unwrap();
        let latest = ck.join("latest");
        std::fs::write(&latest, "step-0000000100").unwrap();
        let state = |want: &str| {
            let s = cell_state(root.path(), &g, 0);
            assert!(s.to_string().contains(want), "want `{want}`, got {s:?}");
            s
        };
        let s = state("started (checkpoint at env step");
        assert!(
            matches!(s, CellState::Started { env_step, .. } if env_step == 100 * ar),
            "{s:?}, action repeat {ar}"
        );
        let mut tried = 0;
        for bad in ["../../etc/passwd", "final", "step-x", ""] {
            std::fs::write(&latest, bad).unwrap();
            assert!(matches!(
                cell_state(root.path(), &g, 0),
                CellState::Started { env_step: 0, .. }
            ));
            tried += 1;
        }
        #[cfg(unix)]
        {
            std::fs::remove_file(&latest).unwrap();
            std::os::unix::fs::symlink("/dev/zero", &latest).unwrap();
            // not a regular file: no checkpoint to resume
            assert!(matches!(
                cell_state(root.path(), &g, 0),
                CellState::NotStarted { .. }
            ));
            tried += 1;
        }
        let failed = failed_file(root.path(), 0);
        std::fs::create_dir_all(failed.parent().unwrap()).unwrap();
        std::fs::File::create(&failed)
            .unwrap()
            .set_len(1 << 30)
            .unwrap();
        assert!(matches!(
            cell_state(root.path(), &g, 0),
            CellState::Failed(_)
        ));
        std::fs::remove_file(&failed).unwrap();
        let done = run.join(files::DONE);
        std::fs::File::create(&done)
            .unwrap()
            .set_len(1 << 30)
            .unwrap();
        assert!(matches!(cell_state(root.path(), &g, 0), CellState::Done(0)));
        std::fs::write(&done, "2000\n").unwrap();
        assert!(matches!(
            cell_state(root.path(), &g, 0),
            CellState::Done(2000)
        ));
        tried += 3;
        eprintln!("{tried} hostile status files tried");
    }

    /// A Dreamer cell's checkpoints are named by env steps: shown as they are.
    #[test]
    fn a_dreamer_cell_shows_its_checkpoint_in_env_steps() {
        let root = tempfile::tempdir().unwrap();
        let dreamer: DreamerExperiment =
            crate::config::dreamer::compose(&crate::config::Request::default()).unwrap();
        let mut g = grid();
        g.cells[0] = Cell {
            name: "cartpole_swingup__dreamer__s1".into(),
            run_dir: "cartpole_swingup__dreamer__s1__20261217-000000".into(),
            config: JobConfig::Dreamer(Box::new(dreamer)),
        };
        let run = root.path().join(&g.cells[0].run_dir);
        std::fs::create_dir_all(run.join(files::CHECKPOINTS)).unwrap();
        std::fs::write(run.join(files::CONFIG), "()").unwrap();
        std::fs::write(
            run.join(files::CHECKPOINTS).join("latest"),
            "step-0000004000",
        )
        .unwrap();
        let s = cell_state(root.path(), &g, 0);
        assert!(
            matches!(s, CellState::Started { env_step: 4000, .. }),
            "{s:?}"
        );
        // and the grid file holding it round-trips
        let text = g.to_ron().unwrap();
        assert!(text.contains("Dreamer("), "{text}");
        assert_eq!(GridFile::parse(&text, Path::new("grid.ron")).unwrap(), g);
    }
}
