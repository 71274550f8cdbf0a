//! The MuJoCo side of a DMC task: model loading from the models folder, and
//! dm_control's way of stepping and resetting (`dm_control/mujoco/engine.py`
//! and `dm_control/rl/control.py`, release 1.0.50).
//!
//! * Stepping is dm_control's default `legacy_step`: for integrators other
//!   than RK4 a control step is `mj_step2` (finishing the step whose
//!   `mj_step1` already ran), `n - 1` times `mj_step`, then `mj_step1`; for
//!   RK4 it is `n` times `mj_step` then `mj_step1`. Either way positions,
//!   velocities and everything derived from them (xpos, xmat, sites,
//!   position/velocity sensors) describe the new state when the reward and
//!   observation are computed; acceleration-stage sensors (touch) lag one
//!   physics step, as in dm_control.
//! * One shortcut, with the same results: for an RK4 model without sensors,
//!   tendons, flexes or skins (cartpole), the trailing `mj_step1` is cut to
//!   the parts whose outputs anything reads before the next step
//!   (`mj_kinematics`, `mj_comPos`, `mj_camlight`: body, geom, site, camera
//!   and light poses for the reward, observation and renderer). The next
//!   `mj_step` starts with a full `mj_forward`, so the trajectory is the same
//!   bit for bit; a test checks that a full `mj_step1` afterwards changes
//!   none of those fields.
//! * `forward` runs `mj_forward` with actuation disabled, as dm_control's
//!   `Physics.reset` / `after_reset` do.
//! * Any new MuJoCo warning during a step or forward (bad qacc, ...) is an
//!   error, as dm_control's `check_invalid_state` raises `PhysicsError`.

use std::path::{Path, PathBuf};

use mujoco_rs::mujoco_c::{mjtDisableBit, mjtIntegrator, mjtWarning};
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};

use crate::error::EnvError;
use crate::task::Task;

/// Environment variable naming the folder with `<domain>.xml` and `common/`.
pub const MODELS_ENV: &str = "RLATTE_DMC_MODELS";

const NWARNING: usize = mjtWarning::mjNWARNING as usize;

/// MuJoCo's warning names, in `mjtWarning` order.
const WARNING_NAMES: [&str; 8] = [
    "INERTIA",
    "CONTACTFULL",
    "CNSTRFULL",
    "BADQPOS",
    "BADQVEL",
    "BADQACC",
    "BADCTRL",
    "VGEOMFULL",
];

/// The data of a loaded model (the data owns its model).
pub type MjDataOwned = MjData<Box<MjModel>>;

/// Where the DMC models live: `explicit`, else `$RLATTE_DMC_MODELS` at run
/// time, else the value cargo's `[env]` gave it at build time.
pub fn resolve_models_dir(explicit: Option<&Path>) -> Result<PathBuf, EnvError> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os(MODELS_ENV) {
        return Ok(PathBuf::from(p));
    }
    if let Some(p) = option_env!("RLATTE_DMC_MODELS") {
        return Ok(PathBuf::from(p));
    }
    Err(EnvError::ModelsMissing {
        path: PathBuf::from(format!("${MODELS_ENV}")),
        reason: format!("no models folder given and {MODELS_ENV} is not set"),
    })
}

/// Keep MuJoCo's warnings (e.g. cheetah.xml's "settotalmass is deprecated"
/// at load) on the console instead of also appending them to
/// `MUJOCO_LOG.TXT` in the working directory.
///
/// # Safety
/// Changes MuJoCo's process-wide log configuration: call it at program start,
/// before any other thread loads a model or steps a simulation.
pub unsafe fn mujoco_log_console_only() {
    let mut cfg = mujoco_rs::prelude::log_config();
    cfg.set_logto_file(false);
    // SAFETY: forwarded to the caller (see above).
    unsafe { mujoco_rs::prelude::set_log_config(cfg) };
}

/// A model and its data, stepped the dm_control way.
pub struct Physics {
    data: MjDataOwned,
    rk4: bool,
    /// RK4 and nothing `mj_step1` computes beyond poses is read (see the module doc).
    poses_only_finish: bool,
    warnings_before: [i32; NWARNING],
}

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics")
            .field("nq", &self.model().ffi().nq)
            .field("nv", &self.model().ffi().nv)
            .field("rk4", &self.rk4)
            .finish()
    }
}

impl Physics {
    /// Load `<models_dir>/<domain>.xml`; a missing folder or file says to run set-up.
    pub fn load(task: Task, models_dir: &Path) -> Result<Self, EnvError> {
        if !models_dir.is_dir() {
            return Err(EnvError::ModelsMissing {
                path: models_dir.to_path_buf(),
                reason: "the folder does not exist".into(),
            });
        }
        let path = models_dir.join(format!("{}.xml", task.domain()));
        if !path.is_file() {
            return Err(EnvError::ModelsMissing {
                path,
                reason: "the model file does not exist".into(),
            });
        }
        let model = MjModel::from_xml(&path).map_err(|e| EnvError::ModelLoad {
            path: path.clone(),
            message: format!("{e:?}"),
        })?;
        let data = MjData::try_new(Box::new(model)).map_err(|e| EnvError::ModelLoad {
            path: path.clone(),
            message: format!("mj_makeData failed: {e:?}"),
        })?;
        let rk4 = data.model().opt().integrator == mjtIntegrator::mjINT_RK4 as i32;
        let m = data.model().ffi();
        let poses_only_finish =
            rk4 && m.nsensor == 0 && m.ntendon == 0 && m.nflex == 0 && m.nskin == 0;
        Ok(Self {
            data,
            rk4,
            poses_only_finish,
            warnings_before: [0; NWARNING],
        })
    }

    /// The model.
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The data (which owns the model).
    pub fn data(&self) -> &MjDataOwned {
        &self.data
    }

    /// Mutable data, e.g. to write qpos/qvel/ctrl.
    pub fn data_mut(&mut self) -> &mut MjDataOwned {
        &mut self.data
    }

    /// Mutable model values (geom positions, damping, ...), for the task's
    /// reset-time edits.
    pub(crate) fn model_values_mut(&mut self) -> &mut MjModel {
        // SAFETY: callers only write values into existing model arrays
        // (geom_pos, geom_size, dof_damping, site_rgba); no size, count,
        // address table or plugin changes, so the data's buffers stay valid.
        unsafe { self.data.model_mut() }
    }

    /// True when the model integrates with RK4 (cartpole).
    pub fn is_rk4(&self) -> bool {
        self.rk4
    }

    /// True when a control step ends with poses only instead of a full
    /// `mj_step1` (RK4 without sensors, tendons, flexes or skins; see the module doc).
    pub fn finishes_with_poses_only(&self) -> bool {
        self.poses_only_finish
    }

    /// Physics timestep in seconds.
    pub fn timestep(&self) -> f64 {
        self.model().opt().timestep
    }

    /// Id of the named element, or an error naming it.
    pub fn id(
        &self,
        task: Task,
        kind: MjtObjBase,
        kind_name: &'static str,
        name: &'static str,
    ) -> Result<usize, EnvError> {
        self.model()
            .name_to_id(kind, name)
            .ok_or(EnvError::MissingElement {
                task: task.name(),
                kind: kind_name,
                name,
            })
    }

    /// `(address, dim)` of the named sensor in `sensordata`.
    pub fn sensor(&self, task: Task, name: &'static str) -> Result<(usize, usize), EnvError> {
        let id = self.id(task, MjtObjBase::mjOBJ_SENSOR, "sensor", name)?;
        let m = self.model();
        Ok((m.sensor_adr()[id] as usize, m.sensor_dim()[id] as usize))
    }

    fn snapshot_warnings(&mut self) {
        for (b, w) in self
            .warnings_before
            .iter_mut()
            .zip(self.data.warning().iter())
        {
            *b = w.number;
        }
    }

    fn check_warnings(&self) -> Result<(), EnvError> {
        let new: Vec<&str> = self
            .data
            .warning()
            .iter()
            .zip(self.warnings_before.iter())
            .enumerate()
            .filter(|(_, (w, b))| w.number > **b)
            .map(|(i, _)| WARNING_NAMES.get(i).copied().unwrap_or("UNKNOWN"))
            .collect();
        if new.is_empty() {
            Ok(())
        } else {
            Err(EnvError::Physics(new.join(", ")))
        }
    }

    /// `mj_forward` with actuation disabled (dm_control's `after_reset`).
    pub fn forward(&mut self) -> Result<(), EnvError> {
        self.snapshot_warnings();
        let actuation = mjtDisableBit::mjDSBL_ACTUATION as i32;
        let old = self.data.model_opt().disableflags;
        self.data.model_opt_mut().disableflags = old | actuation;
        self.data.forward();
        self.data.model_opt_mut().disableflags = old;
        self.check_warnings()
    }

    /// `mj_resetData` then [`Physics::forward`] (dm_control's `Physics.reset`).
    /// A warning from this forward is ignored, as dm_control's `reset_context` does.
    pub fn reset(&mut self) {
        self.data.reset();
        let _ = self.forward();
    }

    /// Advance `nstep` physics steps with dm_control's legacy stepping, using
    /// the controls already in `ctrl`.
    pub fn step(&mut self, nstep: usize) -> Result<(), EnvError> {
        self.snapshot_warnings();
        if self.rk4 {
            for _ in 0..nstep {
                self.data.step();
            }
        } else if nstep > 0 {
            self.data.step2();
            for _ in 1..nstep {
                self.data.step();
            }
        }
        if self.poses_only_finish {
            self.data.kinematics();
            self.data.com_pos();
            self.data.camlight();
        } else {
            self.data.step1();
        }
        self.check_warnings()
    }

    /// Raw physics: `nstep` plain `mj_step` calls, no task logic and no
    /// trailing `mj_step1` (the floor the benches compare a control step to).
    pub fn raw_steps(&mut self, nstep: usize) {
        for _ in 0..nstep {
            self.data.step();
        }
    }

    /// Number of active contacts.
    pub fn ncon(&self) -> usize {
        self.data.ncon().max(0) as usize
    }
}
