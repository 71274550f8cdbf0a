//! `grid.ron`: the resolved cells of a grid written for Slurm, one per array
//! task, each with its run folder's name and its full configuration, so a
//! compute node needs nothing but this file and the binary.

use crate::config::ExperimentConfig;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The `format` field of every grid file.
pub const FORMAT: &str = "rlatte-grid";
/// The version this binary writes and reads.
pub const VERSION: u32 = 1;
/// The file name inside the runs folder.
pub const FILE_NAME: &str = "grid.ron";
/// Largest grid file read (a cell's configuration is about 3 KB).
const MAX_BYTES: u64 = 64 << 20;

/// One cell: one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cell {
    /// `<task>__<label>__s<seed>`: the prefix of its run folders.
    pub name: String,
    /// The run folder it starts in when none exists yet (inside the runs folder).
    pub run_dir: String,
    /// The resolved configuration.
    pub config: ExperimentConfig,
}

/// A grid file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`] when written by this binary.
    pub version: u32,
    /// The commit of the binary that wrote it.
    pub git_commit: String,
    /// When it was written (UTC, `YYYYmmdd-HHMMSS`).
    pub created_utc: String,
    /// The cells, in array-task order.
    pub cells: Vec<Cell>,
}

/// The fields read before the rest, to tell another version from a broken file.
#[derive(Deserialize)]
struct Header {
    #[serde(default)]
    format: String,
    /// 0: absent.
    #[serde(default)]
    version: u32,
}

impl GridFile {
    /// Read and check a grid file.
    pub fn read(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|e| {
            anyhow!(
                "cannot read the grid file {} on host {}: {e}. The runs folder must be on \
                 storage that the submitting node and every compute node share (a cluster \
                 file system, not a node's /tmp)",
                path.display(),
                crate::run_lock::host_name()
            )
        })?;
        if meta.len() > MAX_BYTES {
            bail!(
                "{} is {} bytes: not a grid file (at most {MAX_BYTES})",
                path.display(),
                meta.len()
            );
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Self::parse(&text, path)
    }

    /// Parse the text of a grid file (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let at =
            |e: ron::error::SpannedError| anyhow!("{}:{}: {}", path.display(), e.position, e.code);
        let header: Header = ron::from_str(text).map_err(at)?;
        if header.format != FORMAT {
            bail!(
                "{} is not an rlatte grid file (its `format` is not \"{FORMAT}\")",
                path.display()
            );
        }
        match header.version {
            VERSION => {}
            0 => bail!("{} has no `version`", path.display()),
            v => bail!(
                "{} is a version {v} grid file; this rlatte reads version {VERSION}: write it \
                 again with this binary's `sweep ... --slurm`",
                path.display()
            ),
        }
        let grid: GridFile = ron::from_str(text).map_err(at)?;
        for (i, c) in grid.cells.iter().enumerate() {
            c.config
                .validate_or_bail()
                .with_context(|| format!("{}: cell {i} ({})", path.display(), c.name))?;
            let plain = !c.run_dir.is_empty()
                && !c.run_dir.contains(['/', '\\'])
                && c.run_dir != "."
                && c.run_dir != ".."
                && c.run_dir.starts_with(&format!("{}__", c.name));
            if !plain {
                bail!(
                    "{}: cell {i}: run_dir `{}` is not a folder name starting with `{}__`",
                    path.display(),
                    c.run_dir,
                    c.name
                );
            }
        }
        Ok(grid)
    }

    /// The file's text.
    pub fn to_ron(&self) -> Result<String> {
        let pretty = ron::ser::PrettyConfig::new().struct_names(false);
        Ok(ron::ser::to_string_pretty(self, pretty)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> GridFile {
        GridFile {
            format: FORMAT.into(),
            version: VERSION,
            git_commit: "abc".into(),
            created_utc: "20261217-000000".into(),
            cells: vec![Cell {
                name: "cartpole_swingup__rlatte__s1".into(),
                run_dir: "cartpole_swingup__rlatte__s1__20261217-000000".into(),
                config: ExperimentConfig::default(),
            }],
        }
    }

    #[test]
    fn a_grid_round_trips_and_bad_ones_say_why() {
        let p = Path::new("grid.ron");
        let g = grid();
        let text = g.to_ron().unwrap();
        assert_eq!(GridFile::parse(&text, p).unwrap(), g);

        let v2 = text.replacen("version: 1", "version: 2", 1);
        let e = GridFile::parse(&v2, p).unwrap_err().to_string();
        assert!(e.contains("version 2 grid file"), "{e}");
        let other = text.replacen(FORMAT, "something-else", 1);
        let e = GridFile::parse(&other, p).unwrap_err().to_string();
        assert!(e.contains("not an rlatte grid file"), "{e}");
        let e = format!(
            "{:#}",
            GridFile::parse(&text[..text.len() / 2], p).unwrap_err()
        );
        assert!(e.starts_with("grid.ron:"), "{e}");
        let escape = text.replacen(
            "cartpole_swingup__rlatte__s1__20261217-000000",
            "../../etc",
            1,
        );
        let e = GridFile::parse(&escape, p).unwrap_err().to_string();
        assert!(e.contains("is not a folder name"), "{e}");
        let bad = text.replacen("batch_size: 128", "batch_size: 0", 1);
        assert_ne!(bad, text);
        let e = format!("{:#}", GridFile::parse(&bad, p).unwrap_err());
        assert!(e.contains("cell 0") && e.contains("batch_size"), "{e}");
    }

    #[test]
    fn a_missing_grid_file_points_at_shared_storage() {
        let e = GridFile::read(Path::new("/nonexistent/grid.ron"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("storage that the submitting node and every compute node share"),
            "{e}"
        );
    }
}
