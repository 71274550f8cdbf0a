//! Atomic file and folder writing (temporary file or folder in the same
//! folder, fsync, rename) and
//! little-endian helpers shared by the replay format and checkpoints.

use std::fs::{self, File};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use crate::error::{Result, SacError};

/// Write `path` atomically: `write` fills a temporary file next to it, which is
/// flushed, synced and renamed over `path`. A crash mid-write leaves the old
/// file (or none) in place, never a partial one.
pub fn atomic_write(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<()> {
    let tmp = temp_path(path);
    let result = (|| -> std::io::Result<()> {
        let file = File::create(&tmp)?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        w.flush()?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(SacError::io(&tmp, e));
    }
    fs::rename(&tmp, path).map_err(|e| SacError::io(path, e))?;
    if let Some(dir) = path.parent() {
        // Persist the rename itself; not every platform allows opening a folder.
        if let Ok(d) = File::open(if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        }) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Create folder `dir` atomically: `fill` writes its contents into a
/// temporary sibling folder, which is renamed to `dir` once complete (an
/// existing `dir` is replaced; on failure the temporary folder is removed
/// and `dir` is left as it was). Used for checkpoint folders.
pub fn atomic_dir<E: From<SacError>>(
    dir: &Path,
    fill: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let name = dir
        .file_name()
        .ok_or_else(|| SacError::Input(format!("folder path {} has no name", dir.display())))?
        .to_string_lossy()
        .into_owned();
    let tmp = dir.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| SacError::io(&tmp, e))?;
    }
    fs::create_dir_all(&tmp).map_err(|e| SacError::io(&tmp, e))?;
    if let Err(e) = fill(&tmp) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if dir.exists() {
        let old = dir.with_file_name(format!(".{name}.old-{}", std::process::id()));
        fs::rename(dir, &old).map_err(|e| SacError::io(dir, e))?;
        fs::rename(&tmp, dir).map_err(|e| SacError::io(dir, e))?;
        let _ = fs::remove_dir_all(&old);
    } else {
        fs::rename(&tmp, dir).map_err(|e| SacError::io(dir, e))?;
    }
    Ok(())
}

/// The temporary file `atomic_write` uses for `path`.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(format!(".tmp-{}", std::process::id()));
    path.with_file_name(name)
}

/// Write a u64 little-endian.
pub(crate) fn put_u64(w: &mut impl Write, v: u64) -> std::io::Result<()> {
    w.write_all(&v.to_le_bytes())
}

/// Write f32 values little-endian, in chunks.
pub(crate) fn put_f32s(w: &mut impl Write, v: &[f32]) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(4 * 4096);
    for chunk in v.chunks(4096) {
        buf.clear();
        for x in chunk {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        w.write_all(&buf)?;
    }
    Ok(())
}

/// Write u64 values little-endian, in chunks.
pub(crate) fn put_u64s(w: &mut impl Write, v: &[u64]) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(8 * 4096);
    for chunk in v.chunks(4096) {
        buf.clear();
        for x in chunk {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        w.write_all(&buf)?;
    }
    Ok(())
}

/// Read a u64 little-endian.
pub(crate) fn get_u64(r: &mut impl Read) -> std::io::Result<u64> {
    let mut b = [0u8; 8];
    r.read_exact(&mut b)?;
    Ok(u64::from_le_bytes(b))
}

/// Fill `out` with f32 values read little-endian.
pub(crate) fn get_f32s(r: &mut impl Read, out: &mut [f32]) -> std::io::Result<()> {
    let mut buf = vec![0u8; 4 * 4096];
    for chunk in out.chunks_mut(4096) {
        let bytes = &mut buf[..4 * chunk.len()];
        r.read_exact(bytes)?;
        for (x, b) in chunk.iter_mut().zip(bytes.chunks_exact(4)) {
            *x = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
    }
    Ok(())
}

/// Fill `out` with u64 values read little-endian.
pub(crate) fn get_u64s(r: &mut impl Read, out: &mut [u64]) -> std::io::Result<()> {
    let mut buf = vec![0u8; 8 * 4096];
    for chunk in out.chunks_mut(4096) {
        let bytes = &mut buf[..8 * chunk.len()];
        r.read_exact(bytes)?;
        for (x, b) in chunk.iter_mut().zip(bytes.chunks_exact(8)) {
            let mut a = [0u8; 8];
            a.copy_from_slice(b);
            *x = u64::from_le_bytes(a);
        }
    }
    Ok(())
}
