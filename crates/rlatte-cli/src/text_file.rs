//! Reading a text file a user can hand us (a CSV for `plot` or a resume, a
//! behaviour-cloning summary), bounded: only regular files are opened (a
//! device such as /dev/zero, or a FIFO that would block, is an error), at
//! most `limit` bytes are read, and the text must be UTF-8. Every error
//! names the file.

use anyhow::{bail, Context, Result};
use std::io::Read;
use std::path::Path;

/// Largest CSV the CLI reads (train.csv of a 500k-step run with a row every
/// update is about 60 MB).
pub const CSV_LIMIT: u64 = 512 << 20;

/// Largest JSON side file (summary.json, a collect sidecar) the CLI reads.
pub const JSON_LIMIT: u64 = 16 << 20;

/// The whole of `path` as UTF-8 text, refusing anything over `limit` bytes
/// or not a regular file.
pub fn read_text(path: &Path, limit: u64) -> Result<String> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("cannot read {}", path.display()))?;
    if !meta.is_file() {
        bail!("cannot read {}: not a regular file", path.display());
    }
    if meta.len() > limit {
        bail!(
            "cannot read {}: {} bytes, more than the {limit} this file may hold",
            path.display(),
            meta.len()
        );
    }
    let file =
        std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    // the size can change between the check and the read: read at most one
    // byte past the limit whatever it says now
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .with_context(|| format!("cannot read {}", path.display()))?;
    if bytes.len() as u64 > limit {
        bail!(
            "cannot read {}: it grew past {limit} bytes while read",
            path.display()
        );
    }
    String::from_utf8(bytes).map_err(|e| {
        anyhow::anyhow!(
            "cannot read {}: not UTF-8 text (byte {})",
            path.display(),
            e.utf8_error().valid_up_to()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_text_and_refuses_big_odd_and_binary_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.csv");
        std::fs::write(&p, "step,return\n1,2\n").unwrap();
        assert_eq!(read_text(&p, 100).unwrap(), "step,return\n1,2\n");
        let e = read_text(&p, 5).unwrap_err().to_string();
        assert!(e.contains("a.csv") && e.contains("more than the 5"), "{e}");
        std::fs::write(&p, b"ok\xff").unwrap();
        let e = read_text(&p, 100).unwrap_err().to_string();
        assert!(e.contains("not UTF-8") && e.contains("byte 2"), "{e}");
        let e = read_text(dir.path(), 100).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        let e = read_text(&dir.path().join("missing.csv"), 100).unwrap_err();
        assert!(format!("{e:#}").contains("missing.csv"), "{e:#}");
        #[cfg(unix)]
        {
            let z = dir.path().join("zero.csv");
            std::os::unix::fs::symlink("/dev/zero", &z).unwrap();
            let e = read_text(&z, 100).unwrap_err().to_string();
            assert!(e.contains("not a regular file"), "{e}");
        }
        // a sparse gigabyte is refused from its size, not read
        let big = dir.path().join("big.csv");
        std::fs::File::create(&big)
            .unwrap()
            .set_len(1 << 30)
            .unwrap();
        let e = read_text(&big, CSV_LIMIT).unwrap_err().to_string();
        assert!(e.contains("more than"), "{e}");
    }
}
