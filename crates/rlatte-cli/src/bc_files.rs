//! The files of the behaviour-cloning pipeline, one typed reader and writer
//! each, shared by the commands that write them and those that read them:
//! `bc.csv` (one run's per-epoch metrics, [`BcRow`]), `summary.json` (a bc
//! folder's study, [`BcSummary`]), both written by `rlatte bc` and read by
//! `plot`, and the collect sidecar `<data>.json` ([`CollectMeta`]), written
//! by `rlatte collect` and read by `rlatte bc` to find the expert's run.
//! Readers go through [`crate::text_file`] (bounded) and name the file and
//! line in their errors; the JSON writers are atomic (a temporary file, then
//! a rename), while `rlatte bc` appends `bc.csv` a row per epoch
//! ([`BC_HEADER`], [`BcRow::to_csv_line`]).

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File name of one run's per-epoch metrics, inside `lr<lr>_seed<seed>/`.
pub const BC_CSV: &str = "bc.csv";
/// File name of a bc folder's summary (selected learning rate, architecture).
pub const SUMMARY_JSON: &str = "summary.json";
/// The header `rlatte bc` writes.
pub const BC_HEADER: [&str; 7] = [
    "epoch",
    "lr",
    "seed",
    "train_nll",
    "val_nll",
    "val_mse",
    "env_return",
];

/// One row of `bc.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BcRow {
    /// Epoch (0 = before training).
    pub epoch: u64,
    /// Learning rate of the run.
    pub lr: f64,
    /// Seed of the run.
    pub seed: u64,
    /// Training NLL of the epoch (empty at epoch 0).
    pub train_nll: Option<f64>,
    /// Validation NLL.
    pub val_nll: f64,
    /// Validation action MSE.
    pub val_mse: f64,
    /// Environment return (empty on epochs without an evaluation).
    pub env_return: Option<f64>,
}

/// Read one `bc.csv`; errors name the file and the line.
pub fn read_bc_csv(path: &Path) -> Result<Vec<BcRow>> {
    let text = crate::text_file::read_text(path, crate::text_file::CSV_LIMIT)?;
    let mut rdr = crate::csv::reader(&text);
    let header = BC_HEADER.join(",");
    let first = crate::csv::header_line(&mut rdr, path)?;
    if first.is_empty() {
        bail!(
            "{}:1: empty file (expected the header `{header}`)",
            path.display()
        );
    }
    if first.trim_end() != header {
        bail!(
            "{}:1: unexpected header `{first}` (expected `{header}`)",
            path.display()
        );
    }
    let mut rows: Vec<BcRow> = Vec::new();
    // a set, not a scan of `rows`: a long hostile file must not take n² time
    let mut epochs = std::collections::HashSet::new();
    for r in rdr.records() {
        let (line, rec) = crate::csv::located(r, path)?;
        let Some(c) = crate::csv::cells(&rec) else {
            continue;
        };
        let l = c.join(",");
        let at = || format!("{}:{line}", path.display());
        if c.len() != BC_HEADER.len() {
            bail!(
                "{}: malformed row `{l}`: {} cells, expected {}",
                at(),
                c.len(),
                BC_HEADER.len()
            );
        }
        let num = |col: usize| -> Result<f64> {
            c[col].trim().parse::<f64>().with_context(|| {
                format!(
                    "{}: `{}` is not a number in column `{}`",
                    at(),
                    c[col],
                    BC_HEADER[col]
                )
            })
        };
        let opt = |col: usize| -> Result<Option<f64>> {
            if c[col].trim().is_empty() {
                Ok(None)
            } else {
                num(col).map(Some)
            }
        };
        let int = |col: usize| -> Result<u64> {
            c[col].trim().parse::<u64>().with_context(|| {
                format!(
                    "{}: `{}` is not a non-negative integer in column `{}`",
                    at(),
                    c[col],
                    BC_HEADER[col]
                )
            })
        };
        let row = BcRow {
            epoch: int(0)?,
            lr: num(1)?,
            seed: int(2)?,
            train_nll: opt(3)?,
            val_nll: num(4)?,
            val_mse: num(5)?,
            env_return: opt(6)?,
        };
        if let Some(first) = rows.first() {
            if !same_lr(first.lr, row.lr) || first.seed != row.seed {
                bail!(
                    "{}: lr {} seed {} differ from the file's first row (lr {} seed {})",
                    at(),
                    row.lr,
                    row.seed,
                    first.lr,
                    first.seed
                );
            }
        }
        if !epochs.insert(row.epoch) {
            bail!("{}: epoch {} appears twice", at(), row.epoch);
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Learning rates are compared up to printing round-off (CSV vs JSON).
pub fn same_lr(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs())
}

impl BcRow {
    /// The row as `bc.csv` holds it (no newline); the reader reads it back
    /// exactly (floats in Rust's shortest round-trip form).
    pub fn to_csv_line(self) -> String {
        let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
        format!(
            "{},{},{},{},{},{},{}",
            self.epoch,
            self.lr,
            self.seed,
            opt(self.train_nll),
            self.val_nll,
            self.val_mse,
            opt(self.env_return)
        )
    }
}

/// What `summary.json` holds: the study of one architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BcSummary {
    /// The dataset.
    #[serde(default)]
    pub data: PathBuf,
    /// Architecture label (`rlatte`, `pixel-32`, `pixel-64`).
    #[serde(default)]
    pub architecture: Option<String>,
    /// Augmentation label (`none`, `crop`).
    #[serde(default)]
    pub augmentation: Option<String>,
    /// Trainable parameters of the policy.
    #[serde(default)]
    pub params: usize,
    /// Transitions in the dataset.
    #[serde(default)]
    pub transitions: usize,
    /// Episodes in the dataset.
    #[serde(default)]
    pub episodes: usize,
    /// Epochs per run.
    #[serde(default)]
    pub epochs: usize,
    /// The learning rate selected (lowest final validation NLL over seeds).
    pub best_lr: f64,
    /// Per learning rate (`{:e}`): `(seed, final val NLL, final val MSE)`.
    #[serde(default)]
    pub final_seed_val_nll_val_mse: BTreeMap<String, Vec<(u64, f64, f64)>>,
    /// The BC configuration, as `Debug` text.
    #[serde(default)]
    pub config: String,
}

impl BcSummary {
    /// The figure's line label: `<architecture>[ + <augmentation>]`.
    pub fn label(&self) -> Option<String> {
        let arch = self.architecture.as_deref()?;
        Some(match self.augmentation.as_deref() {
            Some(aug) if aug != "none" => format!("{arch} + {aug}"),
            _ => arch.to_string(),
        })
    }

    /// Read `path`; errors name it.
    pub fn read(path: &Path) -> Result<Self> {
        read_json(path)
    }

    /// Write `dir/summary.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        write_json(&dir.join(SUMMARY_JSON), self)
    }
}

/// `<data>.json` next to a dataset from `rlatte collect`: where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectMeta {
    /// The expert's run folder.
    pub run_dir: PathBuf,
    /// The checkpoint the expert acted from.
    pub checkpoint: PathBuf,
    /// The expert's training env steps at that checkpoint.
    pub expert_env_steps: u64,
    /// What the expert observed (`pixels` or `state`).
    pub expert_observation: String,
    /// The task.
    pub task: String,
    /// Action repeat of the dataset's env.
    pub action_repeat: u64,
    /// One stored frame: (channels, height, width).
    pub frame: (usize, usize, usize),
    /// Frames per observation.
    pub frame_stack: usize,
    /// Transitions stored.
    pub transitions: usize,
    /// Episodes that ended inside the dataset.
    pub complete_episodes: usize,
    /// Mean return of the complete episodes (NaN when none; written as null).
    pub mean_return: Option<f64>,
    /// Return of each complete episode.
    pub returns: Vec<f64>,
    /// The expert sampled its actions.
    pub stochastic: bool,
}

impl CollectMeta {
    /// The sidecar of the dataset `data`: `<data>.json`.
    pub fn path_of(data: &Path) -> PathBuf {
        let mut s = data.as_os_str().to_owned();
        s.push(".json");
        PathBuf::from(s)
    }

    /// Read the sidecar of the dataset `data`; errors name it.
    pub fn read_for(data: &Path) -> Result<Self> {
        read_json(&Self::path_of(data))
    }

    /// Write the sidecar of the dataset `data` atomically.
    pub fn write_for(&self, data: &Path) -> Result<()> {
        write_json(&Self::path_of(data), self)
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = crate::text_file::read_text(path, crate::text_file::JSON_LIMIT)?;
    serde_json::from_str(&text).map_err(|e| {
        let what = match e.classify() {
            serde_json::error::Category::Data => "unexpected content",
            _ => "not valid JSON",
        };
        anyhow::anyhow!(
            "{}:{}:{}: {what}: {e}",
            path.display(),
            e.line(),
            e.column()
        )
    })
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    crate::atomic_file::write(path, text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_format_reads_back_what_its_writer_wrote() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("lr3e-4_seed1");
        std::fs::create_dir_all(&run).unwrap();
        let rows = [
            BcRow {
                epoch: 0,
                lr: 3e-4,
                seed: 1,
                train_nll: None,
                val_nll: 12.5,
                val_mse: 0.1,
                env_return: None,
            },
            BcRow {
                epoch: 1,
                lr: 3e-4,
                seed: 1,
                train_nll: Some(-1.0 / 3.0),
                val_nll: 0.1 + 0.2,
                val_mse: 1e-300,
                env_return: Some(812.25),
            },
        ];
        let mut text = BC_HEADER.join(",") + "\n";
        for r in &rows {
            text += &(r.to_csv_line() + "\n");
        }
        std::fs::write(run.join(BC_CSV), text).unwrap();
        assert_eq!(read_bc_csv(&run.join(BC_CSV)).unwrap(), rows);

        let summary = BcSummary {
            data: "data/cup.replay".into(),
            architecture: Some("pixel-64".into()),
            augmentation: Some("crop".into()),
            params: 1234,
            transitions: 100_000,
            episodes: 400,
            epochs: 20,
            best_lr: 3e-4,
            final_seed_val_nll_val_mse: [("3e-4".to_string(), vec![(1, -2.5, 0.01)])].into(),
            config: "BcConfig { .. }".into(),
        };
        summary.write(dir.path()).unwrap();
        let back = BcSummary::read(&dir.path().join(SUMMARY_JSON)).unwrap();
        assert_eq!(back, summary);
        assert_eq!(back.label().as_deref(), Some("pixel-64 + crop"));
        // an older or hand-made summary with only the selected lr still reads
        std::fs::write(dir.path().join(SUMMARY_JSON), r#"{"best_lr": 0.001}"#).unwrap();
        let min = BcSummary::read(&dir.path().join(SUMMARY_JSON)).unwrap();
        assert_eq!((min.best_lr, min.label()), (0.001, None));

        let data = dir.path().join("cup.replay");
        let meta = CollectMeta {
            run_dir: "runs/expert".into(),
            checkpoint: "runs/expert/checkpoints/final".into(),
            expert_env_steps: 100_000,
            expert_observation: "state".into(),
            task: "ball_in_cup_catch".into(),
            action_repeat: 4,
            frame: (3, 100, 100),
            frame_stack: 3,
            transitions: 300,
            complete_episodes: 1,
            mean_return: Some(973.0),
            returns: vec![973.0],
            stochastic: false,
        };
        meta.write_for(&data).unwrap();
        assert!(dir.path().join("cup.replay.json").is_file());
        assert_eq!(CollectMeta::read_for(&data).unwrap(), meta);
    }

    #[test]
    fn bad_side_files_name_the_file_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("d.replay");
        let side = CollectMeta::path_of(&data);
        std::fs::write(&side, "{\n  \"run_dir\": 3\n}").unwrap();
        let e = CollectMeta::read_for(&data).unwrap_err().to_string();
        assert!(e.contains("d.replay.json:2:"), "{e}");
        std::fs::write(&side, "not json").unwrap();
        let e = CollectMeta::read_for(&data).unwrap_err().to_string();
        assert!(e.contains("d.replay.json:1:"), "{e}");
        std::fs::File::create(&side)
            .unwrap()
            .set_len(1 << 30)
            .unwrap();
        let e = CollectMeta::read_for(&data).unwrap_err().to_string();
        assert!(e.contains("more than"), "{e}");
        let s = dir.path().join(SUMMARY_JSON);
        std::fs::write(&s, r#"{"architecture": "rlatte"}"#).unwrap();
        let e = BcSummary::read(&s).unwrap_err().to_string();
        assert!(e.contains("best_lr"), "{e}");
    }
}
