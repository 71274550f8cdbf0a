//! Where set-up puts things (`.mujoco/lib`, `.mujoco/dmc/suite`,
//! `.mujoco/manifest`) and what it fetches (the two pinned wheels).

use std::path::{Path, PathBuf};

/// The MuJoCo version mujoco-rs 7.0.0 binds.
pub const MUJOCO_VERSION: &str = "3.17.0";
/// The dm_control release whose suite models match MuJoCo 3.17.0.
pub const DM_CONTROL_VERSION: &str = "1.0.50";
/// The versioned library file name (also its SONAME).
pub const MUJOCO_LIB: &str = "libmujoco.so.3.17.0";
/// The unversioned link name mujoco-rs's build script looks for.
pub const MUJOCO_LINK: &str = "libmujoco.so";
/// The models the seven tasks load; set-up checks these exist.
pub const REQUIRED_MODELS: [&str; 10] = [
    "cartpole.xml",
    "walker.xml",
    "cheetah.xml",
    "finger.xml",
    "reacher.xml",
    "ball_in_cup.xml",
    "hopper.xml",
    "common/materials.xml",
    "common/skybox.xml",
    "common/visual.xml",
];

/// A pinned Python wheel set-up takes files out of.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WheelSpec {
    /// The project name on the package index, e.g. `dm-control`.
    pub project: &'static str,
    /// The pinned version.
    pub version: &'static str,
    /// The name as it appears in wheel file names and `.dist-info`, e.g.
    /// `dm_control`.
    pub dist_name: &'static str,
}

impl WheelSpec {
    /// The pip requirement, e.g. `mujoco==3.17.0`.
    pub fn requirement(&self) -> String {
        format!("{}=={}", self.project, self.version)
    }

    /// The prefix every file name of this wheel starts with, e.g.
    /// `mujoco-3.17.0-`.
    pub fn file_prefix(&self) -> String {
        format!("{}-{}-", self.dist_name, self.version)
    }

    /// The wheel's `.dist-info` folder inside the archive.
    pub fn dist_info(&self) -> String {
        format!("{}-{}.dist-info", self.dist_name, self.version)
    }
}

/// The `mujoco==3.17.0` wheel (holds `mujoco/libmujoco.so.3.17.0`).
pub const MUJOCO_WHEEL: WheelSpec = WheelSpec {
    project: "mujoco",
    version: MUJOCO_VERSION,
    dist_name: "mujoco",
};

/// The `dm-control==1.0.50` wheel (holds `dm_control/suite/*.xml`).
pub const DM_CONTROL_WHEEL: WheelSpec = WheelSpec {
    project: "dm-control",
    version: DM_CONTROL_VERSION,
    dist_name: "dm_control",
};

/// The project-local folders set-up manages, all under `<root>/.mujoco`.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The workspace root.
    pub root: PathBuf,
    /// `<root>/.mujoco`: everything set-up writes lives here.
    pub base: PathBuf,
}

impl Layout {
    /// The layout for the workspace at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        let root = root.into();
        let base = root.join(".mujoco");
        Layout { root, base }
    }

    /// `.mujoco/lib`: `libmujoco.so.3.17.0` and the `libmujoco.so` link.
    pub fn lib_dir(&self) -> PathBuf {
        self.base.join("lib")
    }

    /// `.mujoco/dmc/suite`: the DMC models, with `common/`.
    pub fn models_dir(&self) -> PathBuf {
        self.base.join("dmc").join("suite")
    }

    /// `.mujoco/manifest`: versions and checksums recorded at first download.
    pub fn manifest(&self) -> PathBuf {
        self.base.join("manifest")
    }

    /// A path relative to `.mujoco`, as the manifest names files.
    pub fn rel(&self, path: &Path) -> String {
        path.strip_prefix(&self.base)
            .unwrap_or(path)
            .to_string_lossy()
            .into_owned()
    }
}
