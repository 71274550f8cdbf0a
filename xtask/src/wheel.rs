//! Taking files out of a wheel (a zip archive) and checking them: the
//! archive is read by Python's `zipfile` (CRC-checked), then the wheel's own
//! `METADATA` (name, version) and `RECORD` (a sha256 per member) are checked
//! here in Rust.
//!
//! Why Python and not the `zip` crate: set-up needs python3 + pip to
//! download the wheel anyway, and adding `zip` to xtask would change the
//! features of the `zip` that candle-core uses whenever the whole workspace
//! is built, so candle-core would be compiled twice (once for `-p` builds,
//! once for `--workspace` builds).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::error::{Result, SetupError};
use crate::hash;
use crate::layout::WheelSpec;

/// Extracts the members named by `selectors` into `dest`, streaming each
/// through `zipfile` (which checks its CRC). A selector is an exact member
/// name, or `dir/*suffix` for the files directly in `dir` ending in
/// `suffix`. Prints the extracted names, one a line. Exit 3: unreadable
/// archive; 4: cannot write.
const EXTRACT_PY: &str = r#"
import os, shutil, sys, zipfile, zlib
wheel, dest, selectors = sys.argv[1], sys.argv[2], sys.argv[3:]
def wanted(name):
    for s in selectors:
        if "*" in s:
            d, pat = s.rsplit("/", 1)
            suffix = pat[1:]
            parent, _, base = name.rpartition("/")
            if parent == d and base.endswith(suffix) and len(base) > len(suffix):
                return True
        elif name == s:
            return True
    return False
bad = (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, ValueError, RuntimeError)
try:
    zf = zipfile.ZipFile(wheel)
    infos = zf.infolist()
except bad as e:
    print(e, file=sys.stderr); sys.exit(3)
except OSError as e:
    print(e, file=sys.stderr); sys.exit(4)
for info in infos:
    name = info.filename
    if name.endswith("/") or not wanted(name):
        continue
    parts = name.split("/")
    if name.startswith("/") or ".." in parts or "" in parts:
        print("unsafe member name %r" % name, file=sys.stderr); sys.exit(3)
    out = os.path.join(dest, *parts)
    try:
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with zf.open(info) as src, open(out, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
    except bad as e:
        print("%s: %s" % (name, e), file=sys.stderr); sys.exit(3)
    except OSError as e:
        print("%s: %s" % (out, e), file=sys.stderr); sys.exit(4)
    print(name)
"#;

/// Files taken out of a wheel, verified against its METADATA and RECORD.
#[derive(Debug)]
pub struct Extracted {
    /// The folder they were extracted into (member paths below it).
    pub dir: PathBuf,
    /// The payload members (not the `.dist-info` files), sorted.
    pub members: Vec<String>,
}

/// Extracts `selectors` (see [`EXTRACT_PY`]'s rules: exact names or
/// `dir/*suffix`) from `wheel_path` into `dest` and checks them: the
/// `.dist-info/METADATA` must name `spec`'s project and version, every
/// `required` member must be there, and every extracted member must match
/// its sha256 in `.dist-info/RECORD`.
pub fn extract_verified(
    python: &str,
    spec: &WheelSpec,
    wheel_path: &Path,
    dest: &Path,
    selectors: &[String],
    required: &[String],
) -> Result<Extracted> {
    let wheel = wheel_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let metadata = format!("{}/METADATA", spec.dist_info());
    let record = format!("{}/RECORD", spec.dist_info());
    let output = Command::new(python)
        .arg("-c")
        .arg(EXTRACT_PY)
        .arg(wheel_path)
        .arg(dest)
        .args([&metadata, &record])
        .args(selectors)
        .output()
        .map_err(|e| SetupError::Python {
            detail: format!("cannot start `{python}` to read the wheel: {e}"),
        })?;
    let stderr = String::from_utf8_lossy(&output.stderr).trim().to_string();
    match output.status.code() {
        Some(0) => {}
        Some(3) => {
            return Err(SetupError::CorruptArchive {
                wheel,
                detail: stderr,
            })
        }
        Some(4) => {
            return Err(SetupError::io(
                "extract into",
                dest,
                std::io::Error::other(stderr),
            ))
        }
        _ => {
            return Err(SetupError::Python {
                detail: format!("`{python}` failed while reading {wheel}: {stderr}"),
            })
        }
    }
    let names: Vec<String> = String::from_utf8_lossy(&output.stdout)
        .lines()
        .map(str::to_string)
        .collect();
    let contents = |detail: String| SetupError::WheelContents {
        wheel: wheel.clone(),
        detail,
    };
    for needed in [&metadata, &record] {
        if !names.contains(needed) {
            return Err(contents(format!("it has no {needed}")));
        }
    }
    check_metadata(spec, &read_text(&dest.join(&metadata))?).map_err(contents)?;
    let record_hashes = parse_record(&read_text(&dest.join(&record))?);
    let mut members: Vec<String> = names
        .into_iter()
        .filter(|n| *n != metadata && *n != record)
        .collect();
    members.sort();
    for need in required {
        if !members.contains(need) {
            return Err(contents(format!("it has no {need}")));
        }
    }
    for member in &members {
        let Some(expected) = record_hashes.get(member) else {
            return Err(contents(format!("{member} has no sha256 in its RECORD")));
        };
        let digest = hash::sha256_file_raw(&dest.join(member))?;
        let actual = hash::base64_urlsafe_nopad(&digest);
        if &actual != expected {
            return Err(contents(format!(
                "{member} does not match its RECORD (sha256={actual}, RECORD says {expected})"
            )));
        }
    }
    Ok(Extracted {
        dir: dest.to_path_buf(),
        members,
    })
}

fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| SetupError::io("read", path, e))?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

/// Normalised project name (PEP 503): lower case, runs of `-_.` as `-`.
fn normalise(name: &str) -> String {
    let mut out = String::new();
    let mut sep = false;
    for c in name.trim().chars() {
        if matches!(c, '-' | '_' | '.') {
            sep = true;
        } else {
            if sep && !out.is_empty() {
                out.push('-');
            }
            sep = false;
            out.push(c.to_ascii_lowercase());
        }
    }
    out
}

/// Checks the `Name:` and `Version:` headers of a wheel's METADATA.
fn check_metadata(spec: &WheelSpec, text: &str) -> std::result::Result<(), String> {
    let header = |key: &str| {
        text.lines()
            .take_while(|l| !l.is_empty())
            .find_map(|l| l.strip_prefix(key).map(|v| v.trim().to_string()))
    };
    let name = header("Name:").ok_or("its METADATA has no Name")?;
    let version = header("Version:").ok_or("its METADATA has no Version")?;
    if normalise(&name) != normalise(spec.project) {
        return Err(format!("its METADATA names {name}, not {}", spec.project));
    }
    if version != spec.version {
        return Err(format!(
            "it is version {version} of {}, not {}",
            spec.project, spec.version
        ));
    }
    Ok(())
}

/// `member -> base64 sha256` from RECORD lines `path,sha256=<digest>,size`.
fn parse_record(text: &str) -> HashMap<String, String> {
    text.lines()
        .filter_map(|line| {
            let mut fields = line.rsplitn(3, ',');
            let _size = fields.next()?;
            let digest = fields.next()?.strip_prefix("sha256=")?;
            let path = fields.next()?.trim_matches('"');
            Some((path.to_string(), digest.to_string()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::DM_CONTROL_WHEEL;

    #[test]
    fn names_are_normalised_like_pip() {
        assert_eq!(normalise("dm_control"), normalise("dm-control"));
        assert_eq!(normalise("DM.Control"), "dm-control");
        assert_ne!(normalise("mujoco"), normalise("dm-control"));
    }

    #[test]
    fn metadata_version_is_checked() {
        let ok = "Metadata-Version: 2.1\nName: dm_control\nVersion: 1.0.50\n\nbody";
        assert!(check_metadata(&DM_CONTROL_WHEEL, ok).is_ok());
        let old = ok.replace("1.0.50", "1.0.49");
        assert!(check_metadata(&DM_CONTROL_WHEEL, &old)
            .unwrap_err()
            .contains("1.0.49"));
        let other = ok.replace("dm_control", "mujoco");
        assert!(check_metadata(&DM_CONTROL_WHEEL, &other).is_err());
    }

    #[test]
    fn record_lines_are_parsed_including_commas_in_paths() {
        let text = "a/b.xml,sha256=abc_-,12\n\"a/c,d.xml\",sha256=xyz,3\nx/RECORD,,\n";
        let r = parse_record(text);
        assert_eq!(r.get("a/b.xml").map(String::as_str), Some("abc_-"));
        assert_eq!(r.get("a/c,d.xml").map(String::as_str), Some("xyz"));
        assert!(!r.contains_key("x/RECORD"));
    }
}
