//! File-system helpers that never leave half-written files: temporary
//! folders beside the target (same file system, so `rename` is atomic),
//! atomic writes, atomic symlink replacement, and removal of temporaries a
//! killed run left behind.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Result, SetupError};

/// Every temporary name set-up creates starts with this, then `<pid>-`.
pub const TMP_PREFIX: &str = ".tmp-";

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh temporary name `.tmp-<pid>-<n>-<what>`.
pub fn tmp_name(what: &str) -> String {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("{TMP_PREFIX}{}-{n}{nanos:x}-{what}", std::process::id())
}

/// Creates `dir` and its parents.
pub fn create_dir_all(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| SetupError::io("create folder", dir, e))
}

/// A temporary folder removed (with its contents) when dropped.
#[derive(Debug)]
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    /// Creates a fresh temporary folder inside `parent` (created if needed).
    pub fn new_in(parent: &Path, what: &str) -> Result<TempDir> {
        create_dir_all(parent)?;
        let path = parent.join(tmp_name(what));
        std::fs::create_dir(&path).map_err(|e| SetupError::io("create folder", &path, e))?;
        Ok(TempDir { path })
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder,
/// synced, then renamed over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    create_dir_all(dir)?;
    let tmp = dir.join(tmp_name("write"));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })()
    .map_err(|e| SetupError::io("write", &tmp, e))
    .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| SetupError::io("write", path, e)));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Makes `link` a symlink to `target` (a relative name), replacing whatever
/// is there atomically.
pub fn replace_symlink(target: &str, link: &Path) -> Result<()> {
    let dir = link.parent().unwrap_or(Path::new("."));
    let tmp = dir.join(tmp_name("link"));
    std::os::unix::fs::symlink(target, &tmp)
        .map_err(|e| SetupError::io("create symlink", &tmp, e))?;
    std::fs::rename(&tmp, link).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        SetupError::io("create symlink", link, e)
    })
}

/// Whether `link` is a symlink whose target is exactly `target`.
pub fn is_symlink_to(link: &Path, target: &str) -> bool {
    std::fs::read_link(link).is_ok_and(|t| t == Path::new(target))
}

/// Removes `.tmp-<pid>-*` entries in `dir` whose process is gone (left by a
/// killed run). Only on systems with `/proc`; errors are ignored.
pub fn remove_stale_temporaries(dir: &Path) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(TMP_PREFIX)) else {
            continue;
        };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists() {
            continue;
        }
        let path = entry.path();
        let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
        let _ = if is_dir {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_atomic_replaces_and_leaves_no_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f");
        write_atomic(&file, b"one").unwrap();
        write_atomic(&file, b"two").unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn temp_dir_is_removed_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let path = {
            let t = TempDir::new_in(dir.path(), "x").unwrap();
            std::fs::write(t.path().join("a"), b"a").unwrap();
            t.path().to_path_buf()
        };
        assert!(!path.exists());
    }

    #[test]
    fn stale_temporaries_of_dead_processes_are_removed_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        // pid 0 never names a process folder in /proc.
        let stale = dir.path().join(format!("{TMP_PREFIX}0-1-x"));
        let live = dir
            .path()
            .join(format!("{TMP_PREFIX}{}-1-x", std::process::id()));
        std::fs::create_dir(&stale).unwrap();
        std::fs::write(&live, b"").unwrap();
        remove_stale_temporaries(dir.path());
        assert!(!stale.exists());
        assert!(live.exists());
    }

    #[test]
    fn replace_symlink_points_at_the_target() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("libx.so");
        std::fs::write(&link, b"a regular file first").unwrap();
        replace_symlink("libx.so.1", &link).unwrap();
        assert!(is_symlink_to(&link, "libx.so.1"));
        assert!(!is_symlink_to(&link, "libx.so.2"));
    }
}
