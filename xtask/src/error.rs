//! [`SetupError`]: every way `cargo xtask setup` can fail, each with the
//! reason and what to do about it.

use std::fmt;
use std::path::PathBuf;

/// A set-up failure. Its `Display` text is what the user reads: the cause,
/// then a line starting with "What to do:".
#[derive(Debug)]
pub enum SetupError {
    /// `python3` or its `pip` module could not be started.
    Python {
        /// What went wrong when starting python3 / pip.
        detail: String,
    },
    /// `pip download` ran but failed (index unreachable, no matching wheel...).
    Download {
        /// The requirement pip was asked for, e.g. `mujoco==3.17.0`.
        requirement: String,
        /// The tail of pip's output.
        detail: String,
    },
    /// The downloaded wheel is not a readable zip archive (corrupt or partial
    /// download).
    CorruptArchive {
        /// The wheel file name.
        wheel: String,
        /// What the zip reader reported.
        detail: String,
    },
    /// The wheel is a valid archive but not what we expected (wrong version,
    /// missing member, a member that does not match the wheel's RECORD).
    WheelContents {
        /// The wheel file name.
        wheel: String,
        /// What is wrong with it.
        detail: String,
    },
    /// A re-downloaded wheel differs from the one recorded at first download.
    WheelChanged {
        /// The wheel file name.
        wheel: String,
        /// sha256 recorded in the manifest.
        expected: String,
        /// sha256 of the new download.
        actual: String,
        /// The manifest file.
        manifest: PathBuf,
    },
    /// An installed file no longer matches the checksum recorded when it was
    /// installed.
    Checksum {
        /// The file whose content changed.
        path: PathBuf,
        /// sha256 recorded in the manifest.
        expected: String,
        /// sha256 of the file now.
        actual: String,
        /// The manifest file.
        manifest: PathBuf,
    },
    /// The manifest exists but cannot be read or parsed.
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// `MUJOCO_DYNAMIC_LINK_DIR` points at something that is not a usable
    /// MuJoCo 3.17.0 library folder.
    UserMujoco {
        /// The folder named by the variable.
        dir: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// `RLATTE_DMC_MODELS` points at a folder without the models we need.
    UserModels {
        /// The folder named by the variable.
        dir: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// Headless GL packages are missing and we are not root.
    GlMissing {
        /// The missing Debian packages.
        packages: Vec<String>,
    },
    /// Installing the headless GL packages with apt-get failed.
    GlInstall {
        /// The missing Debian packages.
        packages: Vec<String>,
        /// What apt-get reported.
        detail: String,
    },
    /// A file-system operation failed.
    Io {
        /// What we were doing, e.g. "create folder".
        action: &'static str,
        /// The path involved.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Shorthand for results of the set-up steps.
pub type Result<T, E = SetupError> = std::result::Result<T, E>;

impl SetupError {
    /// Wraps an I/O error with what we were doing and where.
    pub fn io(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SetupError::Io {
            action,
            path: path.into(),
            source,
        }
    }
}

const OWN_COPIES: &str = "or point MUJOCO_DYNAMIC_LINK_DIR (a MuJoCo 3.17.0 lib/ folder) and \
RLATTE_DMC_MODELS (a dm_control/suite folder) at your own copies (see README.md)";

impl fmt::Display for SetupError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SetupError::Python { detail } => write!(
                f,
                "cannot run pip: {detail}\nWhat to do: install Python 3 with pip \
                 (Debian: `apt-get install python3-pip`; python3 must be on PATH), {OWN_COPIES}."
            ),
            SetupError::Download {
                requirement,
                detail,
            } => write!(
                f,
                "`pip download {requirement}` failed:\n{detail}\nWhat to do: check the network \
                 connection to the Python package index (pip honours PIP_INDEX_URL, \
                 HTTPS_PROXY; offline: PIP_NO_INDEX=1 PIP_FIND_LINKS=<folder with the wheel>), \
                 then run `cargo xtask setup` again, {OWN_COPIES}."
            ),
            SetupError::CorruptArchive { wheel, detail } => write!(
                f,
                "the downloaded wheel {wheel} is corrupt or partial (not a readable wheel \
                 archive): {detail}\nNothing was installed from it and the previous state is \
                 kept.\nWhat to do: run `cargo xtask setup` again; if it fails the same way, \
                 clear pip's cache (`python3 -m pip cache purge`) and retry, {OWN_COPIES}."
            ),
            SetupError::WheelContents { wheel, detail } => write!(
                f,
                "the wheel {wheel} is not what set-up expects: {detail}; nothing was installed \
                 from it and the previous state is kept.\nWhat to do: clear pip's cache \
                 (`python3 -m pip cache purge`) and run `cargo xtask setup` again, {OWN_COPIES}."
            ),
            SetupError::WheelChanged {
                wheel,
                expected,
                actual,
                manifest,
            } => write!(
                f,
                "the re-downloaded wheel {wheel} has sha256 {actual}, but the first download \
                 recorded sha256 {expected} in {}; nothing was installed from it.\nWhat to do: \
                 if you trust the new download (e.g. the index re-published the file), delete \
                 {} and run `cargo xtask setup` again to record it afresh; otherwise check your \
                 package index or proxy.",
                manifest.display(),
                manifest.display()
            ),
            SetupError::Checksum {
                path,
                expected,
                actual,
                manifest,
            } => write!(
                f,
                "wrong checksum: {} has sha256 {actual}, but {} recorded sha256 {expected} when \
                 it was installed; the file was changed or corrupted (nothing was modified).\n\
                 What to do: delete {} and run `cargo xtask setup` again to restore it from the \
                 recorded download; to start over completely, delete the whole {} folder.",
                path.display(),
                manifest.display(),
                path.display(),
                manifest
                    .parent()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default()
            ),
            SetupError::Manifest { path, detail } => write!(
                f,
                "cannot read the set-up manifest {}: {detail}\nWhat to do: delete {} and run \
                 `cargo xtask setup` again (it downloads and verifies everything afresh).",
                path.display(),
                path.display()
            ),
            SetupError::UserMujoco { dir, detail } => write!(
                f,
                "MUJOCO_DYNAMIC_LINK_DIR={} is not a usable MuJoCo 3.17.0 library folder: \
                 {detail}\nWhat to do: point MUJOCO_DYNAMIC_LINK_DIR at the absolute path of \
                 the lib/ folder of a MuJoCo 3.17.0 release (it must hold libmujoco.so and \
                 libmujoco.so.3.17.0), or unset it to let `cargo xtask setup` download MuJoCo \
                 into .mujoco/lib.",
                dir.display()
            ),
            SetupError::UserModels { dir, detail } => write!(
                f,
                "RLATTE_DMC_MODELS={} is not a usable DMC model folder: {detail}\nWhat to do: \
                 point RLATTE_DMC_MODELS at a copy of dm_control 1.0.50's dm_control/suite \
                 folder (with its common/ subfolder), or unset it to let `cargo xtask setup` \
                 extract the models into .mujoco/dmc/suite.",
                dir.display()
            ),
            SetupError::GlMissing { packages } => write!(
                f,
                "headless OpenGL packages are missing: {}; set-up installs them only when run \
                 as root.\nWhat to do: run `sudo apt-get update && sudo apt-get install -y {}` \
                 (or ask an administrator), then run `cargo xtask setup` again. If you provide \
                 EGL/OSMesa some other way, set RLATTE_SKIP_GL_CHECK=1.",
                packages.join(", "),
                packages.join(" ")
            ),
            SetupError::GlInstall { packages, detail } => write!(
                f,
                "installing the headless OpenGL packages ({}) with apt-get failed:\n{detail}\n\
                 What to do: run `apt-get update && apt-get install -y {}` yourself and fix \
                 what it reports, then run `cargo xtask setup` again.",
                packages.join(", "),
                packages.join(" ")
            ),
            SetupError::Io {
                action,
                path,
                source,
            } => write!(
                f,
                "cannot {action} {}: {source}\nWhat to do: make sure the folder is writable and \
                 the disk is not full, then run `cargo xtask setup` again (the previous state \
                 is kept), {OWN_COPIES}.",
                path.display()
            ),
        }
    }
}

impl std::error::Error for SetupError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SetupError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
