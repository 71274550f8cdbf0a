//! Getting a wheel file: the [`Fetcher`] trait (so tests can hand set-up a
//! fake wheel) and [`PipFetcher`], which runs `python3 -m pip download`.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::error::{Result, SetupError};
use crate::layout::WheelSpec;

/// Produces the wheel file for a [`WheelSpec`].
pub trait Fetcher {
    /// Puts the wheel for `wheel` into the empty folder `dest` and returns
    /// its path. The file may be corrupt: the caller verifies it.
    fn fetch(&self, wheel: &WheelSpec, dest: &Path) -> Result<PathBuf>;
}

/// Downloads wheels with `python3 -m pip download --no-deps
/// --only-binary=:all: <project>==<version>`. pip's own settings apply
/// (PIP_INDEX_URL, PIP_FIND_LINKS, PIP_NO_INDEX, proxies, its cache).
#[derive(Debug, Clone)]
pub struct PipFetcher {
    /// The Python interpreter to run, normally `python3`.
    pub python: String,
}

impl Default for PipFetcher {
    fn default() -> Self {
        PipFetcher {
            python: "python3".into(),
        }
    }
}

impl Fetcher for PipFetcher {
    fn fetch(&self, wheel: &WheelSpec, dest: &Path) -> Result<PathBuf> {
        let requirement = wheel.requirement();
        eprintln!("setup: downloading {requirement} with pip ...");
        let output = Command::new(&self.python)
            .args(["-m", "pip", "download", "--no-deps", "--only-binary=:all:"])
            .args([
                "--disable-pip-version-check",
                "--no-input",
                "--progress-bar",
                "off",
            ])
            .arg("-d")
            .arg(dest)
            .arg(&requirement)
            .output()
            .map_err(|e| SetupError::Python {
                detail: if e.kind() == std::io::ErrorKind::NotFound {
                    format!("`{}` was not found on PATH", self.python)
                } else {
                    format!("cannot start `{}`: {e}", self.python)
                },
            })?;
        if !output.status.success() {
            let stderr = String::from_utf8_lossy(&output.stderr);
            if stderr.contains("No module named pip") {
                return Err(SetupError::Python {
                    detail: format!("`{} -m pip`: the pip module is not installed", self.python),
                });
            }
            let stdout = String::from_utf8_lossy(&output.stdout);
            let detail = tail(&format!("{stdout}{stderr}"), 15);
            // pip itself rejects unreadable wheels (e.g. a truncated file in
            // its cache or in PIP_FIND_LINKS) and files failing their hash.
            if stderr.contains("is invalid") || stderr.contains("DO NOT MATCH THE HASHES") {
                return Err(SetupError::CorruptArchive {
                    wheel: requirement,
                    detail,
                });
            }
            return Err(SetupError::Download {
                requirement,
                detail,
            });
        }
        find_wheel(wheel, dest)
    }
}

/// The one `.whl` file in `dir` whose name starts with the wheel's
/// `<dist_name>-<version>-`.
pub fn find_wheel(wheel: &WheelSpec, dir: &Path) -> Result<PathBuf> {
    let prefix = wheel.file_prefix().to_ascii_lowercase();
    let entries = std::fs::read_dir(dir).map_err(|e| SetupError::io("read folder", dir, e))?;
    let mut found: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .map(|n| n.to_ascii_lowercase())
                .is_some_and(|n| n.starts_with(&prefix) && n.ends_with(".whl"))
        })
        .collect();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(SetupError::Download {
            requirement: wheel.requirement(),
            detail: format!(
                "pip finished but left no {}*.whl in {}",
                wheel.file_prefix(),
                dir.display()
            ),
        }),
        _ => Err(SetupError::Download {
            requirement: wheel.requirement(),
            detail: format!("pip left several matching wheels in {}", dir.display()),
        }),
    }
}

/// The last `n` lines of `text`.
pub fn tail(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.trim_end().lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}
