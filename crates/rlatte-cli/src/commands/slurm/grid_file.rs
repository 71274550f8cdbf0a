//! `grid.ron`: the resolved cells of a grid written for Slurm, one per array
//! task, each with its run folder's name and its full configuration, so a
//! compute node needs nothing but this file and the binary.

use crate::commands::grid::JobConfig;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The `format` field of every grid file.
pub const FORMAT: &str = "rlatte-grid";
/// The version this binary writes and reads (2: a cell's configuration is
/// `Sac(…)` or `Dreamer(…)`; version 1 held SAC configurations only).
pub const VERSION: u32 = 2;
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
    pub config: JobConfig,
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
                config: JobConfig::Sac(Box::default()),
            }],
        }
    }

    #[test]
    fn a_grid_round_trips_and_bad_ones_say_why() {
        let p = Path::new("grid.ron");
        let g = grid();
        let text = g.to_ron().unwrap();
        assert_eq!(GridFile::parse(&text, p).unwrap(), g);

        let v1 = text.replacen("version: 2", "version: 1", 1);
        let e = GridFile::parse(&v1, p).unwrap_err().to_string();
        assert!(e.contains("version 1 grid file"), "{e}");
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

    /// Every truncation and 512 random multi-byte corruptions of a real grid
    /// file: each is an error or a grid that passed every check, never a
    /// panic (proptest catches one and fails the test).
    #[test]
    fn truncated_and_corrupted_grid_files_are_errors_not_panics() {
        use proptest::prelude::*;
        let mut g = grid();
        g.cells.push(Cell {
            name: "walker_walk__pixel__s2".into(),
            run_dir: "walker_walk__pixel__s2__20261217-000000".into(),
            config: JobConfig::Sac(Box::default()),
        });
        let text = g.to_ron().unwrap();
        let p = Path::new("grid.ron");
        let mut truncations = 0;
        for cut in 0..text.len() {
            if text.is_char_boundary(cut) {
                assert!(GridFile::parse(&text[..cut], p).is_err(), "cut at {cut}");
                truncations += 1;
            }
        }
        let accepted = std::cell::Cell::new(0usize);
        let tried = rlatte_testkit::corrupted_copies(text.as_bytes(), 512, |b| {
            // a corrupted file need not be UTF-8: read() would fail on it
            if let Ok(t) = std::str::from_utf8(b) {
                if let Ok(g) = GridFile::parse(t, p) {
                    accepted.set(accepted.get() + 1);
                    for c in &g.cells {
                        prop_assert!(c.config.validate_or_bail().is_ok());
                    }
                }
            }
            Ok(())
        });
        println!(
            "grid.ron: {truncations} truncations, {tried} corrupted copies ({} still valid grids)",
            accepted.get()
        );
        assert_eq!(tried, 512);
        assert!(truncations > 1000);
    }

    #[test]
    fn an_oversized_file_is_refused_before_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(FILE_NAME);
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(MAX_BYTES + 1).unwrap(); // sparse: nothing is written
        let e = GridFile::read(&path).unwrap_err().to_string();
        assert!(e.contains("not a grid file"), "{e}");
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
