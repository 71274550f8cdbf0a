//! `finger_spin` (dm_control `finger.spin`, `suite/finger.py`).
//!
//! * Physics: Euler, timestep 0.01 s, 2 physics steps per control step, 1000 steps.
//! * Fixed model edits (at construction and every reset, as dm_control's
//!   `initialize_episode`): the `hinge` dof's damping is 0.03 (the XML says
//!   0.5), and the `target` and `tip` sites are made invisible (alpha 0).
//! * Reset: `randomize_limited_and_rotational_joints` then a forward pass,
//!   repeated until there is no contact (at most 1000 attempts, else an error).
//! * Reward: 1 if the hinge angular velocity (sensor `hinge_velocity`) ≤ −15, else 0.
//! * State observation (9): `position` = [proximal, distal joint angles
//!   (sensors), tip x − spinner x, tip z − spinner z] = 4, `velocity` =
//!   [proximal_velocity, distal_velocity, hinge_velocity] sensors = 3,
//!   `touch` = log1p([touchtop, touchbottom]) = 2. The touch sensors lag one
//!   physics step, as in dm_control.

use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::randomizers::{JointRandomizer, Sampler};
use super::TaskLogic;
use crate::error::EnvError;
use crate::task::Task;

const TASK: Task = Task::FingerSpin;
const SPIN_VELOCITY: f64 = 15.0;
const HINGE_DAMPING: f64 = 0.03;
const MAX_ATTEMPTS: usize = 1000;

/// Finger spin logic.
#[derive(Debug)]
pub(crate) struct FingerSpin {
    joints: JointRandomizer,
    hinge_dof: usize,
    target_site: usize,
    tip_site: usize,
    proximal: usize,
    distal: usize,
    tip: usize,
    spinner: usize,
    proximal_velocity: usize,
    distal_velocity: usize,
    hinge_velocity: usize,
    touchtop: usize,
    touchbottom: usize,
}

impl FingerSpin {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        let hinge = p.id(TASK, MjtObjBase::mjOBJ_JOINT, "joint", "hinge")?;
        let s = |name| p.sensor(TASK, name).map(|(adr, _)| adr);
        let this = Self {
            joints: JointRandomizer::new(p),
            hinge_dof: p.model().jnt_dofadr()[hinge] as usize,
            target_site: p.id(TASK, MjtObjBase::mjOBJ_SITE, "site", "target")?,
            tip_site: p.id(TASK, MjtObjBase::mjOBJ_SITE, "site", "tip")?,
            proximal: s("proximal")?,
            distal: s("distal")?,
            tip: s("tip")?,
            spinner: s("spinner")?,
            proximal_velocity: s("proximal_velocity")?,
            distal_velocity: s("distal_velocity")?,
            hinge_velocity: s("hinge_velocity")?,
            touchtop: s("touchtop")?,
            touchbottom: s("touchbottom")?,
        };
        this.apply_model_edits(p);
        Ok(this)
    }

    fn apply_model_edits(&self, p: &mut Physics) {
        let m = p.model_values_mut();
        m.site_rgba_mut()[self.target_site][3] = 0.0;
        m.site_rgba_mut()[self.tip_site][3] = 0.0;
        m.dof_damping_mut()[self.hinge_dof] = HINGE_DAMPING;
    }
}

impl TaskLogic for FingerSpin {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        self.apply_model_edits(p);
        for _ in 0..MAX_ATTEMPTS {
            self.joints.apply(p, rng);
            p.forward()?;
            if p.ncon() == 0 || rng.failed() {
                return Ok(());
            }
        }
        Err(EnvError::Other(format!(
            "{TASK}: no collision-free state after {MAX_ATTEMPTS} attempts"
        )))
    }

    fn reward(&self, p: &Physics) -> f64 {
        if p.data().sensordata()[self.hinge_velocity] <= -SPIN_VELOCITY {
            1.0
        } else {
            0.0
        }
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let s = p.data().sensordata();
        out.push(s[self.proximal]);
        out.push(s[self.distal]);
        out.push(s[self.tip] - s[self.spinner]);
        out.push(s[self.tip + 2] - s[self.spinner + 2]);
        out.push(s[self.proximal_velocity]);
        out.push(s[self.distal_velocity]);
        out.push(s[self.hinge_velocity]);
        out.push(s[self.touchtop].ln_1p());
        out.push(s[self.touchbottom].ln_1p());
    }
}
