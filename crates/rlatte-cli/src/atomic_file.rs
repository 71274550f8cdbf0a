//! Writing a whole file atomically: the bytes go to a temporary file next to
//! it (synced), which is then renamed over it, so a reader, a crash or a
//! signal mid-write sees the old file or the new one, never a part. Every
//! file the CLI writes whole goes through here (run-folder files such as
//! `config.ron`, `DONE`, `git_commit.txt` and `machine.csv`, rewritten CSV
//! files, tables, figures, pictures, JSON side files, datasets and videos);
//! files that grow row by row during a run (`eval.csv`, `train.csv`,
//! TensorBoard events) are appended instead, and a resume trims them back
//! through here.
//! The temporary-file rule itself is rlatte-sac's
//! [`rlatte_sac::fileio::atomic_write`], which its checkpoints use.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{bail, Context, Result};

/// Replace `path` by `bytes`, atomically.
pub fn write(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    write_with(path, |w| {
        std::io::Write::write_all(w, bytes.as_ref())?;
        Ok(())
    })
}

/// Replace `path` by what `fill` writes, atomically. When `fill` fails, its
/// error is returned as it is (it says what could not be produced; a
/// failure of the file itself names `path`), the temporary file is removed
/// and `path` is left as it was. Only a regular file (or nothing) is
/// replaced: a rename would put a new file in place of a link, a device
/// such as `/dev/stdout` or a folder, so those are an error, untouched.
pub fn write_with<T>(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> Result<T>,
) -> Result<T> {
    if let Ok(m) = std::fs::symlink_metadata(path) {
        if !m.file_type().is_file() {
            bail!(
                "{} exists and is not a regular file (a link, a device or a folder); \
                 it is not replaced: pass the path of a file",
                path.display()
            );
        }
    }
    let mut filled: Option<Result<T>> = None;
    let written = rlatte_sac::fileio::atomic_write(path, |w| {
        let r = fill(w);
        let failed = r.is_err();
        filled = Some(r);
        if failed {
            Err(std::io::Error::other("the content could not be produced"))
        } else {
            Ok(())
        }
    });
    match (filled, written) {
        (Some(Err(e)), _) => Err(e),
        (_, Err(e)) => Err(e).with_context(|| format!("cannot write {}", path.display())),
        (Some(Ok(v)), Ok(())) => Ok(v),
        (None, Ok(())) => unreachable!("atomic_write calls its closure before it succeeds"),
    }
}

/// Replace `path` by `img` encoded as PNG, atomically.
pub fn write_png(path: &Path, img: &image::RgbImage) -> Result<()> {
    write_with(path, |w| {
        img.write_to(w, image::ImageFormat::Png)
            .with_context(|| format!("cannot encode {} as PNG", path.display()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_write_replaces_the_file_and_leaves_no_temporary() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("config.ron");
        write(&p, "old").unwrap();
        write(&p, "new").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        assert_eq!(names(t.path()), ["config.ron"]);
    }

    #[test]
    fn a_failing_fill_keeps_the_old_file_and_returns_its_error() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("table.md");
        write(&p, "old").unwrap();
        let e = write_with(&p, |w| -> Result<()> {
            std::io::Write::write_all(w, b"half of the n")?;
            anyhow::bail!("the encoder gave up")
        })
        .unwrap_err();
        assert_eq!(format!("{e:#}"), "the encoder gave up");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "old");
        assert_eq!(names(t.path()), ["table.md"]);
    }

    #[test]
    fn a_missing_folder_is_an_error_naming_the_file() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("no/such/DONE");
        let e = write(&p, "1\n").unwrap_err();
        assert!(format!("{e:#}").contains("DONE"), "{e:#}");
        assert!(!p.exists());
    }

    #[test]
    fn links_and_folders_are_not_replaced() {
        let t = tempfile::tempdir().unwrap();
        let target = t.path().join("real.csv");
        write(&target, "kept").unwrap();
        let link = t.path().join("link.csv");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let e = format!("{:#}", write(&link, "new").unwrap_err());
        assert!(
            e.contains("link.csv") && e.contains("not a regular file"),
            "{e}"
        );
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "kept");
        let dir = t.path().join("figs");
        std::fs::create_dir(&dir).unwrap();
        assert!(write(&dir, "x").is_err());
        assert!(dir.is_dir());
        assert_eq!(names(t.path()), ["figs", "link.csv", "real.csv"]);
    }

    #[test]
    fn a_png_reads_back_as_the_same_pixels() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("step_000.png");
        let img =
            image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 90, 7]));
        write_png(&p, &img).unwrap();
        assert_eq!(image::open(&p).unwrap().to_rgb8(), img);
        assert_eq!(names(t.path()), ["step_000.png"]);
    }

    #[test]
    fn the_fill_value_is_returned() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("x.csv");
        let n = write_with(&p, |w| {
            std::io::Write::write_all(w, b"a,b\n")?;
            Ok(4usize)
        })
        .unwrap();
        assert_eq!(n, 4);
        assert_eq!(std::fs::read(&p).unwrap(), b"a,b\n");
    }
}
