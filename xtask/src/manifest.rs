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
        match std::fs::read_to_string(path) {
            Ok(text) => Manifest::parse(&text).map_err(|detail| SetupError::Manifest {
                path: path.to_path_buf(),
                detail,
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Manifest::default()),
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
}
