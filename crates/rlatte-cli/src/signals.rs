//! SIGTERM and SIGINT raise a [`StopFlag`]: the trainer checkpoints at the
//! next agent step and the process exits with [`INTERRUPTED_EXIT`]; `sweep`
//! passes SIGTERM on to its child runs and waits for them. A Slurm cell
//! (`sweep --cell`) also stops on SIGUSR1, the job script's warning that the
//! time limit is near, and then asks Slurm to requeue it. Further signals
//! change nothing (a child may get one from the terminal and one from its
//! parent); SIGKILL stops at once and loses the work since the last checkpoint.

use anyhow::{Context, Result};
use rlatte_sac::StopFlag;
use signal_hook::consts::{SIGINT, SIGTERM, SIGUSR1};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Exit status of a run stopped by a signal after writing its checkpoint
/// (`EX_TEMPFAIL`: try again; `train --resume` or the same `sweep` continues it).
pub const INTERRUPTED_EXIT: u8 = 75;

/// The error a command returns when it stopped on a signal; `main` turns it
/// into [`INTERRUPTED_EXIT`].
#[derive(Debug)]
pub struct Interrupted(pub String);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Interrupted {}

/// A [`StopFlag`] raised by SIGTERM or SIGINT from now on.
pub fn stop_on_signals() -> Result<StopFlag> {
    let flag = StopFlag::new();
    for sig in [SIGTERM, SIGINT] {
        signal_hook::flag::register(sig, flag.as_atomic().clone())
            .context("cannot install a signal handler")?;
    }
    Ok(flag)
}

/// What stops a Slurm cell: a [`StopFlag`] raised by SIGTERM, SIGINT or
/// SIGUSR1, and whether SIGUSR1 (requeue me) was among them.
#[derive(Debug, Clone)]
pub struct CellSignals {
    /// Raised by any of the three.
    pub stop: StopFlag,
    requeue: Arc<AtomicBool>,
}

impl CellSignals {
    /// Install the handlers.
    pub fn install() -> Result<Self> {
        let stop = stop_on_signals()?;
        signal_hook::flag::register(SIGUSR1, stop.as_atomic().clone())
            .context("cannot install a signal handler")?;
        let requeue = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(SIGUSR1, requeue.clone())
            .context("cannot install a signal handler")?;
        Ok(Self { stop, requeue })
    }

    /// Whether SIGUSR1 arrived.
    pub fn requeue_asked(&self) -> bool {
        self.requeue.load(Ordering::SeqCst)
    }
}

/// Send SIGTERM to a child process (it checkpoints and exits with
/// [`INTERRUPTED_EXIT`]). A child that already exited is not an error.
pub fn terminate(child: &std::process::Child) {
    if let Ok(pid) = i32::try_from(child.id()) {
        // SAFETY: kill(2) with a pid we spawned and a valid signal number has no
        // memory-safety preconditions.
        unsafe {
            libc::kill(pid, SIGTERM);
        }
    }
}
