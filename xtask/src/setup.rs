//! `cargo xtask setup`: MuJoCo 3.17.0 into `.mujoco/lib`, the DMC models
//! into `.mujoco/dmc/suite`, the headless GL packages, all verified against
//! `.mujoco/manifest`. Idempotent: when everything is in place it only
//! hashes the installed files (no pip, no writes).

use std::path::{Path, PathBuf};

use crate::error::{Result, SetupError};
use crate::fetch::Fetcher;
use crate::fsutil::{self, TempDir};
use crate::gl::{self, GlOutcome, SystemPackages};
use crate::hash;
use crate::layout::{
    Layout, WheelSpec, DM_CONTROL_WHEEL, MUJOCO_LIB, MUJOCO_LINK, MUJOCO_WHEEL, REQUIRED_MODELS,
};
use crate::manifest::{Component, Manifest};
use crate::wheel;

/// The environment variables set-up reads, captured once so the logic is
/// testable.
#[derive(Debug, Clone, Default)]
pub struct SetupEnv {
    /// `MUJOCO_DYNAMIC_LINK_DIR` (cargo's `[env]` sets it to `.mujoco/lib`
    /// for `cargo xtask` unless the user set it).
    pub mujoco_dir: Option<PathBuf>,
    /// `RLATTE_DMC_MODELS` (likewise defaults to `.mujoco/dmc/suite`).
    pub models_dir: Option<PathBuf>,
    /// `RLATTE_SKIP_GL_CHECK` set to a non-empty value other than `0`.
    pub skip_gl: bool,
}

impl SetupEnv {
    /// Reads the variables from this process's environment.
    pub fn from_process() -> SetupEnv {
        let path = |k: &str| {
            std::env::var_os(k)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        };
        SetupEnv {
            mujoco_dir: path("MUJOCO_DYNAMIC_LINK_DIR"),
            models_dir: path("RLATTE_DMC_MODELS"),
            skip_gl: std::env::var("RLATTE_SKIP_GL_CHECK").is_ok_and(|v| !v.is_empty() && v != "0"),
        }
    }
}

/// What set-up did for MuJoCo or for the models.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Already installed and verified against the manifest; nothing fetched.
    InPlace,
    /// Fetched, verified and installed now (or repaired).
    Installed,
    /// The user's own copy (named by an environment variable), checked.
    UserProvided(PathBuf),
}

/// What a set-up run found and did.
#[derive(Debug, Clone)]
pub struct Report {
    /// The MuJoCo library.
    pub mujoco: Outcome,
    /// The folder holding `libmujoco.so` in use.
    pub mujoco_lib_dir: PathBuf,
    /// The DMC models.
    pub models: Outcome,
    /// The models folder in use.
    pub models_dir: PathBuf,
    /// The headless GL packages.
    pub gl: GlOutcome,
}

/// One set-up run: where, with which fetcher, system and Python.
pub struct Setup<'a> {
    /// The project-local folders.
    pub layout: Layout,
    /// The environment variables.
    pub env: SetupEnv,
    /// Produces wheels (pip, or a fake in tests).
    pub fetcher: &'a dyn Fetcher,
    /// Checks/installs the GL packages (dpkg/apt, or a fake in tests).
    pub system: &'a dyn SystemPackages,
    /// The Python used to read wheels, normally `python3`.
    pub python: String,
}

impl Setup<'_> {
    /// Runs every step: MuJoCo, the models, then the GL packages.
    pub fn run(&self) -> Result<Report> {
        fsutil::remove_stale_temporaries(&self.layout.base);
        fsutil::remove_stale_temporaries(&self.layout.lib_dir());
        fsutil::remove_stale_temporaries(&self.layout.base.join("dmc"));

        let (mujoco, mujoco_lib_dir) =
            match self.user_dir(&self.env.mujoco_dir, self.layout.lib_dir()) {
                Some(dir) => {
                    check_user_mujoco(&dir)?;
                    (Outcome::UserProvided(dir.clone()), dir)
                }
                None => (self.ensure_mujoco()?, self.layout.lib_dir()),
            };
        let (models, models_dir) =
            match self.user_dir(&self.env.models_dir, self.layout.models_dir()) {
                Some(dir) => {
                    check_user_models(&dir)?;
                    (Outcome::UserProvided(dir.clone()), dir)
                }
                None => (self.ensure_models()?, self.layout.models_dir()),
            };
        let gl = if self.env.skip_gl {
            GlOutcome::Skipped
        } else {
            gl::ensure_gl(self.system)?
        };
        Ok(Report {
            mujoco,
            mujoco_lib_dir,
            models,
            models_dir,
            gl,
        })
    }

    /// The user's own folder if `var` names one other than the project-local
    /// `local` (which cargo's `[env]` sets by default).
    fn user_dir(&self, var: &Option<PathBuf>, local: PathBuf) -> Option<PathBuf> {
        let dir = var.as_ref()?;
        (!same_path(dir, &local)).then(|| dir.clone())
    }

    fn load_manifest(&self) -> Result<Manifest> {
        Manifest::load(&self.layout.manifest())
    }

    fn ensure_mujoco(&self) -> Result<Outcome> {
        let lib_rel = format!("lib/{MUJOCO_LIB}");
        let manifest = self.load_manifest()?;
        let recorded = recorded(&manifest, &MUJOCO_WHEEL);
        let lib_dir = self.layout.lib_dir();
        let link = lib_dir.join(MUJOCO_LINK);
        if let Some(rec) = recorded {
            if self.verify_recorded(rec, std::slice::from_ref(&lib_rel))? {
                if fsutil::is_symlink_to(&link, MUJOCO_LIB) {
                    return Ok(Outcome::InPlace);
                }
                fsutil::replace_symlink(MUJOCO_LIB, &link)?;
                return Ok(Outcome::Installed);
            }
        }
        let tmp = TempDir::new_in(&self.layout.base, "mujoco")?;
        let member = format!("mujoco/{MUJOCO_LIB}");
        let (wheel_name, wheel_sha, extracted) = self.fetch_and_extract(
            &MUJOCO_WHEEL,
            recorded,
            &tmp,
            std::slice::from_ref(&member),
            std::slice::from_ref(&member),
        )?;
        let src = extracted.dir.join(&member);
        let lib_sha = hash::sha256_file(&src)?;
        fsutil::create_dir_all(&lib_dir)?;
        let dest = lib_dir.join(MUJOCO_LIB);
        std::fs::rename(&src, &dest).map_err(|e| SetupError::io("install", &dest, e))?;
        fsutil::replace_symlink(MUJOCO_LIB, &link)?;
        self.record(
            &MUJOCO_WHEEL,
            wheel_name,
            wheel_sha,
            [(lib_rel, lib_sha)].into(),
        )?;
        Ok(Outcome::Installed)
    }

    fn ensure_models(&self) -> Result<Outcome> {
        let required_rel: Vec<String> = REQUIRED_MODELS
            .iter()
            .map(|m| format!("dmc/suite/{m}"))
            .collect();
        let manifest = self.load_manifest()?;
        let recorded = recorded(&manifest, &DM_CONTROL_WHEEL);
        if let Some(rec) = recorded {
            if self.verify_recorded(rec, &required_rel)? {
                return Ok(Outcome::InPlace);
            }
        }
        let tmp = TempDir::new_in(&self.layout.base, "dmc")?;
        let selectors = [
            "dm_control/suite/*.xml".to_string(),
            "dm_control/suite/common/*.xml".to_string(),
        ];
        let required: Vec<String> = REQUIRED_MODELS
            .iter()
            .map(|m| format!("dm_control/suite/{m}"))
            .collect();
        let (wheel_name, wheel_sha, extracted) =
            self.fetch_and_extract(&DM_CONTROL_WHEEL, recorded, &tmp, &selectors, &required)?;
        let mut files = std::collections::BTreeMap::new();
        for member in &extracted.members {
            let rel = member.strip_prefix("dm_control/suite/").unwrap_or(member);
            files.insert(
                format!("dmc/suite/{rel}"),
                hash::sha256_file(&extracted.dir.join(member))?,
            );
        }
        let new_dir = extracted.dir.join("dm_control").join("suite");
        swap_dir_into_place(
            &new_dir,
            &self.layout.models_dir(),
            &tmp.path().join("previous"),
        )?;
        self.record(&DM_CONTROL_WHEEL, wheel_name, wheel_sha, files)?;
        Ok(Outcome::Installed)
    }

    /// Checks every file the manifest recorded for a component. A changed
    /// file is an error (nothing is touched); returns `false` when some file
    /// is missing or `required` lists one the manifest does not.
    fn verify_recorded(&self, rec: &Component, required: &[String]) -> Result<bool> {
        let mut complete = required.iter().all(|r| rec.files.contains_key(r));
        for (rel, expected) in &rec.files {
            let path = self.layout.base.join(rel);
            if !path.exists() {
                complete = false;
                continue;
            }
            let actual = hash::sha256_file(&path)?;
            if &actual != expected {
                return Err(SetupError::Checksum {
                    path,
                    expected: expected.clone(),
                    actual,
                    manifest: self.layout.manifest(),
                });
            }
        }
        Ok(complete)
    }

    /// Fetches the wheel into `tmp/download`, extracts and verifies the
    /// members into `tmp/extract`, then checks the wheel against the manifest
    /// (same file name => same sha256 as the first download).
    fn fetch_and_extract(
        &self,
        spec: &WheelSpec,
        recorded: Option<&Component>,
        tmp: &TempDir,
        selectors: &[String],
        required: &[String],
    ) -> Result<(String, String, wheel::Extracted)> {
        let download = tmp.path().join("download");
        let extract = tmp.path().join("extract");
        fsutil::create_dir_all(&download)?;
        fsutil::create_dir_all(&extract)?;
        let wheel_path = self.fetcher.fetch(spec, &download)?;
        let wheel_name = wheel_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let wheel_sha = hash::sha256_file(&wheel_path)?;
        // Corrupt or partial downloads are reported as such first; only a
        // readable, self-consistent wheel is compared with the first download.
        let extracted = wheel::extract_verified(
            &self.python,
            spec,
            &wheel_path,
            &extract,
            selectors,
            required,
        )?;
        if let Some(rec) = recorded {
            if rec.wheel == wheel_name && rec.wheel_sha256 != wheel_sha {
                return Err(SetupError::WheelChanged {
                    wheel: wheel_name,
                    expected: rec.wheel_sha256.clone(),
                    actual: wheel_sha,
                    manifest: self.layout.manifest(),
                });
            }
        }
        Ok((wheel_name, wheel_sha, extracted))
    }

    /// Records a freshly installed component in the manifest (re-read, so a
    /// concurrent change to the other component is kept).
    fn record(
        &self,
        spec: &WheelSpec,
        wheel: String,
        wheel_sha256: String,
        files: std::collections::BTreeMap<String, String>,
    ) -> Result<()> {
        let mut manifest = self.load_manifest().unwrap_or_default();
        manifest.components.insert(
            spec.project.to_string(),
            Component {
                version: spec.version.to_string(),
                wheel,
                wheel_sha256,
                files,
            },
        );
        manifest.save(&self.layout.manifest())
    }
}

/// The manifest's record for `spec`, if it is for the pinned version.
fn recorded<'m>(manifest: &'m Manifest, spec: &WheelSpec) -> Option<&'m Component> {
    manifest
        .components
        .get(spec.project)
        .filter(|c| c.version == spec.version)
}

/// Puts folder `new` at `target`: the old `target` (if any) is first moved
/// to `previous` (which the caller deletes), and moved back if the second
/// rename fails.
fn swap_dir_into_place(new: &Path, target: &Path, previous: &Path) -> Result<()> {
    if let Some(parent) = target.parent() {
        fsutil::create_dir_all(parent)?;
    }
    let had_old = target.symlink_metadata().is_ok();
    if had_old {
        std::fs::rename(target, previous).map_err(|e| SetupError::io("replace", target, e))?;
    }
    if let Err(e) = std::fs::rename(new, target) {
        if had_old {
            let _ = std::fs::rename(previous, target);
        }
        return Err(SetupError::io("install", target, e));
    }
    Ok(())
}

/// Whether two paths name the same place (canonically when both exist,
/// else textually, ignoring trailing slashes).
pub fn same_path(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a.components().eq(b.components()),
    }
}

/// Checks a user's `MUJOCO_DYNAMIC_LINK_DIR`: absolute (mujoco-rs's build
/// script requires it), holding `libmujoco.so` and `libmujoco.so.3.17.0`.
pub fn check_user_mujoco(dir: &Path) -> Result<()> {
    let fail = |detail: String| SetupError::UserMujoco {
        dir: dir.to_path_buf(),
        detail,
    };
    if !dir.is_absolute() {
        return Err(fail(
            "the path is not absolute (mujoco-rs requires an absolute path)".into(),
        ));
    }
    if !dir.is_dir() {
        return Err(fail("no such folder".into()));
    }
    for name in [MUJOCO_LIB, MUJOCO_LINK] {
        if !dir.join(name).is_file() {
            return Err(fail(format!("it has no {name}")));
        }
    }
    Ok(())
}

/// Checks a user's `RLATTE_DMC_MODELS`: a folder with the seven task models
/// and `common/`.
pub fn check_user_models(dir: &Path) -> Result<()> {
    let missing: Vec<&str> = REQUIRED_MODELS
        .iter()
        .copied()
        .filter(|m| !dir.join(m).is_file())
        .collect();
    if missing.is_empty() {
        Ok(())
    } else {
        Err(SetupError::UserModels {
            dir: dir.to_path_buf(),
            detail: format!("missing {}", missing.join(", ")),
        })
    }
}
