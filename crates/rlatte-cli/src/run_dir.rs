//! Run folders: naming (`<task>__<label>__s<seed>__<time>`, the label from
//! `ExperimentConfig::label`, or `dreamer`), starting a fresh run in one
//! (lock, `config.ron`, the recorded git commit), `machine.csv`, pruning
//! superseded checkpoints, and the markers that tell a finished run from an
//! unfinished one. SAC and Dreamer runs share all of it.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::run_lock::RunLock;

/// File names inside a run folder.
pub mod files {
    /// The resolved configuration, written before training starts.
    pub const CONFIG: &str = "config.ron";
    /// The commit the binary was built from (see [`super::git_commit`]).
    pub const GIT_COMMIT: &str = "git_commit.txt";
    /// Evaluation curve: `env_step,mean_return,std_return,episodes`.
    pub const EVAL_CSV: &str = "eval.csv";
    /// Per-episode and per-update training metrics.
    pub const TRAIN_CSV: &str = "train.csv";
    /// Dreamer's per-training-step metrics.
    pub const DREAMER_CSV: &str = "dreamer.csv";
    /// Folder of checkpoints.
    pub const CHECKPOINTS: &str = "checkpoints";
    /// Written when the run reached its env-step budget.
    pub const DONE: &str = "DONE";
    /// One row per start or resume: `started_utc,env_step,cpu_model,conv_isa,conv_precision,threads,git_commit`
    /// (the machine and kernels each stretch of the run used; `conv_isa` is
    /// e.g. `avx2`, or `avx2+winograd` where the 3×3 stride-1 convolutions
    /// run as Winograd).
    pub const MACHINE_CSV: &str = "machine.csv";
}

/// The CPU's model name (`model name` in /proc/cpuinfo), or `unknown`.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".to_string())
}

/// The folder name of a run: `<task>__<label>__s<seed>__<YYYYmmdd-HHMMSS>`.
pub fn run_name(task: &str, encoder_label: &str, seed: u64, time: &str) -> String {
    format!("{task}__{encoder_label}__s{seed}__{time}")
}

/// The prefix shared by all runs of one (task, encoder label, seed), used by `sweep` to find them.
pub fn run_prefix(task: &str, encoder_label: &str, seed: u64) -> String {
    format!("{task}__{encoder_label}__s{seed}__")
}

/// The current UTC time as `YYYYmmdd-HHMMSS`.
pub fn timestamp() -> String {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    format_utc(secs)
}

/// Format seconds since the Unix epoch as `YYYYmmdd-HHMMSS` (UTC).
pub fn format_utc(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// The commit this binary was built from (embedded by build.rs: `git
/// rev-parse HEAD` at build time, `-dirty` when tracked files differed from it,
/// `unknown` when built outside a git checkout).
pub fn git_commit() -> &'static str {
    env!("RLATTE_BUILD_COMMIT")
}

/// An open run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Create (or reuse) the folder and its `checkpoints/` sub-folder.
    pub fn create(root: &Path) -> Result<Self> {
        std::fs::create_dir_all(root.join(files::CHECKPOINTS))
            .with_context(|| format!("cannot create run folder {}", root.display()))?;
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    /// Refuse to start a fresh run in `root` when it already holds one,
    /// unless `restart_attempt` says it holds an attempt that ended before its
    /// first checkpoint. Checked before anything is built or created.
    pub fn ensure_free(root: &Path, restart_attempt: bool) -> Result<()> {
        if root.join(files::CONFIG).exists() && !restart_attempt {
            bail!(
                "{} already holds a run; continue it with `train --resume {}` or pick another --run-dir",
                root.display(),
                root.display()
            );
        }
        Ok(())
    }

    /// Create `root` for a fresh run and take its lock; then, holding it,
    /// clear the attempt it holds (`restart_attempt`; refused when that
    /// attempt has a checkpoint by now) or refuse when another run started
    /// there meanwhile, and write `config_ron` (the resolved configuration)
    /// and the git commit.
    pub fn start(root: &Path, config_ron: &str, restart_attempt: bool) -> Result<(Self, RunLock)> {
        let run = Self::create(root)?;
        let lock = RunLock::acquire(run.path())?;
        if restart_attempt {
            if run.checkpoints().join("latest").exists() {
                bail!(
                    "{} has a checkpoint now; continue it with `train --resume {}`",
                    root.display(),
                    root.display()
                );
            }
            run.clear_attempt()?;
        } else if run.file(files::CONFIG).exists() {
            bail!("{} was started by another run meanwhile", root.display());
        }
        crate::atomic_file::write(&run.file(files::CONFIG), config_ron)?;
        run.write_git_commit()?;
        Ok((run, lock))
    }

    /// Open an existing run folder (it must hold a `config.ron`).
    pub fn open(root: &Path) -> Result<Self> {
        if !root.join(files::CONFIG).is_file() {
            bail!(
                "{} is not a run folder (no {}); pass a folder made by `rlatte train`",
                root.display(),
                files::CONFIG
            );
        }
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    /// The folder itself.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// A file inside the folder.
    pub fn file(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    /// The checkpoints folder.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join(files::CHECKPOINTS)
    }

    /// Remove what an attempt that ended before its first checkpoint left
    /// (configuration, CSV files, commit, machine record, TensorBoard
    /// events), so the run can start again in this folder. Call it holding
    /// the folder's lock.
    pub fn clear_attempt(&self) -> Result<()> {
        for f in [
            files::CONFIG,
            files::EVAL_CSV,
            files::TRAIN_CSV,
            files::DREAMER_CSV,
            files::GIT_COMMIT,
            files::MACHINE_CSV,
        ] {
            let p = self.file(f);
            match std::fs::remove_file(&p) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e).with_context(|| format!("cannot remove {}", p.display())),
            }
        }
        let tb = self.file(crate::tensorboard::DIR);
        match std::fs::remove_dir_all(&tb) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e).with_context(|| format!("cannot remove {}", tb.display())),
        }
    }

    /// Mark the run finished at `env_step`.
    pub fn mark_finished(&self, env_step: u64) -> Result<()> {
        crate::atomic_file::write(&self.file(files::DONE), format!("{env_step}\n"))
    }

    /// Append this process's row to `machine.csv`: the CPU, the kernels the
    /// convolutions of an agent built with `compute` run on it, the rayon
    /// threads and the commit, from `env_step` on. The file is rewritten
    /// whole, atomically.
    pub fn record_machine(
        &self,
        env_step: u64,
        compute: rlatte_nn::kernels::Compute,
    ) -> Result<()> {
        let path = self.file(files::MACHINE_CSV);
        let mut text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                "started_utc,env_step,cpu_model,conv_isa,conv_precision,threads,git_commit\n"
                    .to_string()
            }
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        if !text.ends_with('\n') {
            text.push('\n');
        }
        let k = rlatte_nn::kernels::kernels_in_use(compute);
        let precision = match k.precision {
            rlatte_nn::kernels::ConvPrecision::F32 => "f32",
            rlatte_nn::kernels::ConvPrecision::Bf16 => "bf16",
        };
        text.push_str(&format!(
            "{},{env_step},{},{},{precision},{},{}\n",
            timestamp(),
            cpu_model().replace(',', ";"),
            if k.winograd {
                format!("{}+winograd", k.isa)
            } else {
                k.isa.to_string()
            },
            rayon::current_num_threads(),
            git_commit()
        ));
        crate::atomic_file::write(&path, text)
    }

    /// Record the git commit.
    pub fn write_git_commit(&self) -> Result<()> {
        crate::atomic_file::write(&self.file(files::GIT_COMMIT), format!("{}\n", git_commit()))
    }
}

/// Remove every periodic checkpoint folder (`step-*`) in the checkpoints
/// folder `root` but `keep`: each holds the agent, its optimisers and
/// usually the replay (up to gigabytes), and the newest supersedes the
/// others. A folder that cannot be removed is logged and left.
pub fn prune_checkpoints(root: &Path, keep: &Path) {
    let Ok(entries) = std::fs::read_dir(root) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let periodic = e.file_name().to_string_lossy().starts_with("step-");
        if periodic && p.is_dir() && p != keep {
            if let Err(err) = std::fs::remove_dir_all(&p) {
                tracing::warn!("cannot remove old checkpoint {}: {err}", p.display());
            }
        }
    }
}

/// Runs under `root` whose name starts with `prefix`, newest name last.
pub fn find_runs(root: &Path, prefix: &str) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(root)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .filter(|p| p.join(files::CONFIG).is_file())
        .collect();
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_formatting_matches_known_dates() {
        assert_eq!(format_utc(0), "19700101-000000");
        // 2000-02-29 12:34:56 UTC
        assert_eq!(format_utc(951_827_696), "20000229-123456");
        // 2026-12-14 20:29:19 UTC
        assert_eq!(format_utc(1_797_280_159), "20261214-202919");
    }

    #[test]
    fn names_follow_the_layout() {
        assert_eq!(
            run_name("cartpole_swingup", "rlatte-concat", 3, "20261214-202919"),
            "cartpole_swingup__rlatte-concat__s3__20261214-202919"
        );
        assert!(run_name("a", "pixel", 1, "t").starts_with(&run_prefix("a", "pixel", 1)));
    }
}
