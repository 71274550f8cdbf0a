//! The lock of a run folder: one writer at a time, whether the writers are
//! two local `sweep`s, a local `train` and a Slurm array task, or two
//! instances of one cell.
//!
//! `LOCK` names its owner (host, pid, Slurm job, start time). It is created
//! by hard-linking a fully written temporary file to `LOCK`, which fails when
//! `LOCK` exists (atomic on local file systems and on NFS), and removed when
//! the [`RunLock`] is dropped. A lock left by a process that died without
//! removing it is taken over, with a warning, only where its owner is
//! provably gone: on this host, when its pid is no longer alive; on another
//! host, when it was an earlier instance of this very Slurm job (same job id,
//! lower `SLURM_RESTART_COUNT`: Slurm runs one instance of a job at a time, so
//! a requeued task's earlier instance has ended). Any other existing lock is
//! an error that names the owner and the file to remove.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// File name of the lock inside a run folder.
pub const LOCK_FILE: &str = "LOCK";

/// Who holds a run folder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockOwner {
    /// Host name (`/proc/sys/kernel/hostname`).
    pub host: String,
    /// Process id on that host.
    pub pid: u32,
    /// `SLURM_JOB_ID` when the owner runs as a Slurm job (each array task has its own).
    pub slurm_job: Option<String>,
    /// `<SLURM_ARRAY_JOB_ID>_<SLURM_ARRAY_TASK_ID>`, the id `squeue` shows, for array tasks.
    pub slurm_array_task: Option<String>,
    /// `SLURM_RESTART_COUNT`: how often the job was requeued (unset before the first requeue).
    #[serde(default)]
    pub slurm_restart: Option<u32>,
    /// When the lock was taken (UTC, `YYYYmmdd-HHMMSS`).
    pub since_utc: String,
}

impl LockOwner {
    /// This process.
    pub fn me() -> Self {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let slurm_array_task = match (var("SLURM_ARRAY_JOB_ID"), var("SLURM_ARRAY_TASK_ID")) {
            (Some(j), Some(t)) => Some(format!("{j}_{t}")),
            _ => None,
        };
        Self {
            host: host_name(),
            pid: std::process::id(),
            slurm_job: var("SLURM_JOB_ID"),
            slurm_array_task,
            slurm_restart: var("SLURM_RESTART_COUNT").and_then(|v| v.trim().parse().ok()),
            since_utc: crate::run_dir::timestamp(),
        }
    }

    /// Why the lock of `self` may be taken over by `me`, if it provably may.
    fn gone(&self, me: &LockOwner) -> Option<String> {
        if self.host == me.host {
            // here the pid says it all (a live one may be another process of this job)
            return (self.pid != me.pid && !pid_alive(self.pid))
                .then(|| format!("process {} on this host has exited", self.pid));
        }
        match (&self.slurm_job, &me.slurm_job) {
            (Some(a), Some(b)) if a == b && self.slurm_restart < me.slurm_restart => Some(format!(
                "it belongs to an earlier instance of this Slurm job ({a}), which has ended"
            )),
            _ => None,
        }
    }
}

impl std::fmt::Display for LockOwner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "host {}, pid {}", self.host, self.pid)?;
        match (&self.slurm_array_task, &self.slurm_job) {
            (Some(t), _) => write!(f, ", Slurm job {t}")?,
            (None, Some(j)) => write!(f, ", Slurm job {j}")?,
            _ => {}
        }
        write!(f, ", since {} UTC", self.since_utc)
    }
}

/// The host name, or `unknown`.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".to_string())
}

/// Whether a process with this pid exists on this host.
fn pid_alive(pid: u32) -> bool {
    let Ok(pid) = i32::try_from(pid) else {
        return false;
    };
    // SAFETY: kill(2) with signal 0 only checks for the process; no memory is touched.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Read the owner recorded in a lock file.
pub fn read_owner(path: &Path) -> Result<LockOwner> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("cannot read {}", path.display()))?;
    if meta.len() > 4096 {
        bail!(
            "{} is not a run lock ({} bytes); remove it if no run is using the folder",
            path.display(),
            meta.len()
        );
    }
    let text = crate::text_file::read_text(path, 4096)?;
    ron::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}:{}: not a run lock ({}); remove it if no run is using the folder",
            path.display(),
            e.position,
            e.code
        )
    })
}

/// A held lock on a run folder; dropping it removes `LOCK`.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
    text: String,
}

impl RunLock {
    /// Take the lock of the run folder `dir` (which must exist).
    pub fn acquire(dir: &Path) -> Result<Self> {
        let me = LockOwner::me();
        let text = ron::to_string(&me).context("cannot write a run lock")?;
        let path = dir.join(LOCK_FILE);
        let tmp = dir.join(format!(".{LOCK_FILE}.{}.{}.tmp", me.host, me.pid));
        std::fs::write(&tmp, &text).with_context(|| format!("cannot write {}", tmp.display()))?;
        let result = Self::link(&tmp, &path, &me);
        let _ = std::fs::remove_file(&tmp);
        result?;
        Ok(Self { path, text })
    }

    fn link(tmp: &Path, path: &Path, me: &LockOwner) -> Result<()> {
        // two tries: the second after taking over a lock whose owner is gone
        for _ in 0..2 {
            match std::fs::hard_link(tmp, path) {
                Ok(()) => return Ok(()),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => {
                    return Err(e).with_context(|| format!("cannot create {}", path.display()))
                }
            }
            let owner = read_owner(path)?;
            match owner.gone(me) {
                Some(why) => {
                    tracing::warn!(
                        "taking over the stale lock {} ({owner}): {why}",
                        path.display()
                    );
                    match std::fs::remove_file(path) {
                        Ok(()) => {}
                        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                        Err(e) => {
                            return Err(e)
                                .with_context(|| format!("cannot remove {}", path.display()))
                        }
                    }
                }
                None => bail!(
                    "{} is in use by another run ({owner}); if that run is gone, remove {} and try again",
                    path.parent().unwrap_or(path).display(),
                    path.display()
                ),
            }
        }
        bail!(
            "{} was taken by another run while this one took over its stale lock",
            path.display()
        )
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // remove it only while it is still ours
        if std::fs::read_to_string(&self.path).is_ok_and(|t| t == self.text) {
            if let Err(e) = std::fs::remove_file(&self.path) {
                tracing::warn!("cannot remove {}: {e}", self.path.display());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_until_the_first_drops_its_lock() {
        let dir = tempfile::tempdir().unwrap();
        let lock = RunLock::acquire(dir.path()).unwrap();
        let owner = read_owner(&dir.path().join(LOCK_FILE)).unwrap();
        assert_eq!(owner.pid, std::process::id());
        // our own live pid on our host is not a stale owner
        let err = RunLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(err.contains("in use by another run"), "{err}");
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(lock);
        assert!(!dir.path().join(LOCK_FILE).exists());
        let again = RunLock::acquire(dir.path()).unwrap();
        drop(again);
        // no temporary file is left behind
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    fn owner(host: &str, pid: u32, job: Option<&str>) -> LockOwner {
        LockOwner {
            host: host.into(),
            pid,
            slurm_job: job.map(Into::into),
            slurm_array_task: None,
            slurm_restart: None,
            since_utc: "20261217-000000".into(),
        }
    }

    #[test]
    fn only_provably_gone_owners_are_stale() {
        let mut me = owner(&host_name(), std::process::id(), Some("42"));
        me.slurm_restart = Some(1);
        // an earlier instance of this Slurm job (a requeued task) on another node
        assert!(owner("node7", 1, Some("42")).gone(&me).is_some());
        // the same instance on another node (a multi-node job): not stale
        let mut same = owner("node7", 1, Some("42"));
        same.slurm_restart = Some(1);
        assert!(same.gone(&me).is_none());
        // another job on another host: unknown, so not stale
        assert!(owner("node7", 1, Some("41")).gone(&me).is_none());
        assert!(owner("node7", 1, None).gone(&me).is_none());
        // this host: a live pid is not stale even of the same job (pid 1
        // always exists), an exited one is
        assert!(owner(&host_name(), 1, Some("42")).gone(&me).is_none());
        assert!(owner(&host_name(), 1, None).gone(&me).is_none());
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        assert!(owner(&host_name(), pid, None).gone(&me).is_some());
    }

    /// Every truncation and 256 random corruptions of a lock file: an error
    /// or an owner, never a panic; an oversized file is refused unread.
    #[test]
    fn truncated_corrupted_and_huge_lock_files_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOCK_FILE);
        let text = ron::to_string(&owner("node7", 9, Some("7"))).unwrap();
        for cut in 0..text.len() {
            std::fs::write(&path, &text[..cut]).unwrap();
            assert!(read_owner(&path).is_err(), "cut at {cut}");
        }
        let tried = rlatte_testkit::corrupted_copies(text.as_bytes(), 256, |b| {
            std::fs::write(&path, b).unwrap();
            let _ = read_owner(&path);
            Ok(())
        });
        println!("LOCK: {} truncations, {tried} corrupted copies", text.len());
        assert_eq!(tried, 256);
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(1 << 30).unwrap(); // sparse
        let e = read_owner(&path).unwrap_err().to_string();
        assert!(e.contains("not a run lock"), "{e}");
    }

    #[test]
    fn a_stale_lock_is_taken_over_and_a_live_foreign_one_is_reported() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOCK_FILE);
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        std::fs::write(
            &path,
            ron::to_string(&owner(&host_name(), dead, None)).unwrap(),
        )
        .unwrap();
        let lock = RunLock::acquire(dir.path()).unwrap();
        assert_eq!(read_owner(&path).unwrap().pid, std::process::id());
        drop(lock);
        std::fs::write(
            &path,
            ron::to_string(&owner("node7", 9, Some("7"))).unwrap(),
        )
        .unwrap();
        let err = RunLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(err.contains("host node7, pid 9, Slurm job 7"), "{err}");
        assert!(err.contains("remove"), "{err}");
        // the foreign lock is left as it was
        assert_eq!(read_owner(&path).unwrap().host, "node7");
        std::fs::write(&path, "garbage").unwrap();
        let err = RunLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(err.contains("not a run lock"), "{err}");
    }
}
