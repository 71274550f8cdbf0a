//! `.mujoco/manifest`: for each installed component, the version, the wheel
//! it came from with its sha256 (recorded at first download) and the sha256
//! of every file installed from it. Later runs verify against it.
//!
//! Format (text, one record a line, `#` comments):
//! ```text
//! rlatte-setup-manifest 1
//! component mujoco 3.17.0
//! wheel mujoco-3.17.0-cp311-cp311-manylinux_2_28_x86_64.whl <sha256>
//! file lib/libmujoco.so.3.17.0 <sha256>
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Result, SetupError};
use crate::fsutil;

const HEADER: &str = "rlatte-setup-manifest 1";
/// Largest manifest read: it lists about a hundred files; anything larger is
/// refused before it is read.
const MAX_BYTES: u64 = 4 << 20;

/// What was installed from one wheel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Component {
    /// The wheel's version.
    pub version: String,
    /// The wheel file name.
    pub wheel: String,
    /// sha256 (hex) of the wheel as first downloaded.
    pub wheel_sha256: String,
    /// Installed files, relative to `.mujoco`, with their sha256 (hex).
    pub files: BTreeMap<String, String>,
}

/// The whole manifest: components by project name (`mujoco`, `dm-control`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Manifest {
    /// Installed components by project name.
    pub components: BTreeMap<String, Component>,
}

impl Manifest {
    /// Reads the manifest at `path`; a missing file is an empty manifest.
    pub fn load(path: &Path) -> Result<Manifest> {
        if let Ok(meta) = std::fs::metadata(path) {
            if meta.len() > MAX_BYTES {
                return Err(SetupError::Manifest {
                    path: path.to_path_buf(),
                    detail: format!(
                        "{} bytes, not a manifest (at most {MAX_BYTES} bytes)",
                        meta.len()
                    ),
                });
            }
        }
        match std::fs::read_to_string(path) {
            Ok(text) => Manifest::parse(&text).map_err(|detail| SetupError::Manifest {
                path: path.to_path_buf(),
                detail,
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Manifest::default()),
            Err(e) if e.kind() == std::io::ErrorKind::InvalidData => Err(SetupError::Manifest {
                path: path.to_path_buf(),
                detail: "not UTF-8 text".into(),
            }),
            Err(e) => Err(SetupError::io("read", path, e)),
        }
    }

    /// Parses manifest text; the error says which line is wrong.
    pub fn parse(text: &str) -> std::result::Result<Manifest, String> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        match lines.next() {
            Some((_, HEADER)) => {}
            Some((n, other)) => {
                return Err(format!("line {n}: expected `{HEADER}`, found `{other}`"));
            }
            None => return Err("the file is empty".into()),
        }
        let mut manifest = Manifest::default();
        let mut current: Option<String> = None;
        for (n, line) in lines {
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.as_slice() {
                ["component", name, version] => {
                    let comp = Component {
                        version: version.to_string(),
                        wheel: String::new(),
                        wheel_sha256: String::new(),
                        files: BTreeMap::new(),
                    };
                    if manifest.components.insert(name.to_string(), comp).is_some() {
                        return Err(format!("line {n}: component `{name}` appears twice"));
                    }
                    current = Some(name.to_string());
                }
                [kind @ ("wheel" | "file"), name, sha] => {
                    if !is_sha256_hex(sha) {
                        return Err(format!("line {n}: `{sha}` is not a sha256 (64 hex digits)"));
                    }
                    // set-up reads (hashes) every listed file: only paths
                    // inside `.mujoco`, and a wheel is a plain file name
                    let inside = if *kind == "wheel" {
                        !name.contains('/') && *name != ".." && *name != "."
                    } else {
                        is_relative_inside(name)
                    };
                    if !inside {
                        return Err(format!(
                            "line {n}: `{name}` is not a {} inside the set-up folder",
                            if *kind == "wheel" {
                                "file name"
                            } else {
                                "relative path"
                            }
                        ));
                    }
                    let Some(comp) = current
                        .as_ref()
                        .and_then(|c| manifest.components.get_mut(c))
                    else {
                        return Err(format!("line {n}: `{kind}` before any `component` line"));
                    };
                    if *kind == "wheel" {
                        comp.wheel = name.to_string();
                        comp.wheel_sha256 = sha.to_string();
                    } else {
                        comp.files.insert(name.to_string(), sha.to_string());
                    }
                }
                _ => return Err(format!("line {n}: cannot parse `{line}`")),
            }
        }
        for (name, comp) in &manifest.components {
            if comp.wheel.is_empty() {
                return Err(format!("component `{name}` has no `wheel` line"));
            }
            if comp.files.is_empty() {
                return Err(format!("component `{name}` lists no files"));
            }
        }
        Ok(manifest)
    }

    /// The manifest as text (what [`Manifest::parse`] reads back).
    pub fn render(&self) -> String {
        let mut s = String::new();
        s.push_str("# Written by `cargo xtask setup`: versions and sha256 checksums recorded at\n");
        s.push_str("# first download; every run verifies the installed files against them.\n");
        s.push_str("# Delete this file to make set-up download and record everything afresh.\n");
        s.push_str(HEADER);
        s.push('\n');
        for (name, comp) in &self.components {
            s.push_str(&format!("component {name} {}\n", comp.version));
            s.push_str(&format!("wheel {} {}\n", comp.wheel, comp.wheel_sha256));
            for (file, sha) in &comp.files {
                s.push_str(&format!("file {file} {sha}\n"));
            }
        }
        s
    }

    /// Writes the manifest atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        fsutil::write_atomic(path, self.render().as_bytes())
    }
}

/// A relative path with only normal components (no `/` at the start, no
/// `.` or `..`), so that it names something inside the folder it is joined to.
fn is_relative_inside(p: &str) -> bool {
    !p.is_empty()
        && Path::new(p)
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)))
}

fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Manifest {
        let mut files = BTreeMap::new();
        files.insert("lib/libmujoco.so.3.17.0".to_string(), "a".repeat(64));
        let mut m = Manifest::default();
        m.components.insert(
            "mujoco".into(),
            Component {
                version: "3.17.0".into(),
                wheel: "mujoco-3.17.0-py3-none-any.whl".into(),
                wheel_sha256: "b".repeat(64),
                files,
            },
        );
        m
    }

    #[test]
    fn render_then_parse_round_trips() {
        let m = sample();
        assert_eq!(Manifest::parse(&m.render()).unwrap(), m);
    }

    #[test]
    fn bad_lines_are_rejected_with_the_line_number() {
        let text = sample().render().replace(&"a".repeat(64), "not-a-hash");
        let err = Manifest::parse(&text).unwrap_err();
        assert!(err.contains("not a sha256"), "{err}");
        assert!(Manifest::parse("something else\n")
            .unwrap_err()
            .contains("line 1"));
        assert!(Manifest::parse("").is_err());
        let orphan = format!("{HEADER}\nfile x {}\n", "a".repeat(64));
        assert!(Manifest::parse(&orphan).unwrap_err().contains("before any"));
    }

    #[test]
    fn a_missing_manifest_is_empty() {
        let dir = tempfile::tempdir().unwrap();
        let m = Manifest::load(&dir.path().join("manifest")).unwrap();
        assert!(m.components.is_empty());
    }

    /// Every truncation and 1024 random 1-3 byte corruptions of a manifest,
    /// paths outside the set-up folder, a file that is not UTF-8 and an
    /// oversized one: a manifest whose every file lies inside the folder, or
    /// an error naming the manifest, never a panic.
    #[test]
    fn truncated_corrupted_and_hostile_manifests_are_errors_not_panics() {
        use proptest::prelude::*;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("manifest");
        let mut m = sample();
        let mut dmc = m.components["mujoco"].clone();
        dmc.version = "1.0.28".into();
        dmc.wheel = "dm_control-1.0.28-py3-none-any.whl".into();
        dmc.files = (0..8)
            .map(|i| (format!("dmc/suite/m{i}.xml"), format!("{i:x}").repeat(64)))
            .collect();
        m.components.insert("dm-control".into(), dmc);
        let good = m.render().into_bytes();
        let load = |b: &[u8]| -> std::result::Result<(), TestCaseError> {
            // a new file each time: ext4 flushes a truncated-and-rewritten one on close
            let _ = std::fs::remove_file(&path);
            std::fs::write(&path, b).unwrap();
            match Manifest::load(&path) {
                Ok(m) => {
                    for c in m.components.values() {
                        prop_assert!(c.files.keys().all(|f| is_relative_inside(f)));
                    }
                }
                Err(e) => {
                    let e = e.to_string();
                    prop_assert!(e.contains(&path.display().to_string()), "{}", e);
                }
            }
            Ok(())
        };
        for cut in 0..good.len() {
            load(&good[..cut]).unwrap();
        }
        let tried = rlatte_testkit::corrupted_copies(&good, 1024, load);
        println!(
            "manifest: {} truncations, {tried} corrupted copies",
            good.len()
        );
        assert!(good.len() > 1000);
        assert_eq!(tried, 1024);

        let text = String::from_utf8(good).unwrap();
        for hostile in ["/dev/zero", "../../outside", "dmc/../../x", "./lib", ""] {
            let t = text.replacen("dmc/suite/m0.xml", hostile, 1);
            let e = Manifest::parse(&t).unwrap_err();
            assert!(
                e.contains("inside the set-up folder") || e.contains("cannot parse"),
                "{hostile}: {e}"
            );
        }
        let t = text.replacen("mujoco-3.17.0-py3-none-any.whl", "../w.whl", 1);
        assert!(Manifest::parse(&t).unwrap_err().contains("file name"));
        std::fs::write(&path, b"rlatte-setup-manifest 1\n\xff\n").unwrap();
        let e = Manifest::load(&path).unwrap_err().to_string();
        assert!(e.contains("not UTF-8"), "{e}");
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(1 << 30).unwrap(); // sparse
        let e = Manifest::load(&path).unwrap_err().to_string();
        assert!(e.contains("not a manifest"), "{e}");
    }
}
