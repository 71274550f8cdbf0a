//! `hopper_stand` (dm_control `hopper.stand`, `suite/hopper.py`).
//!
//! * Physics: Euler, timestep 0.005 s, 4 physics steps per control step, 1000 steps.
//! * Reset: `randomize_limited_and_rotational_joints` (limited joints uniform
//!   in their range, the root rotation uniform in [−π, π], root slides
//!   untouched), qvel 0.
//! * Reward: standing · small_control with standing = 1 if the torso's centre
//!   of mass is 0.6–2 above the foot's (`xipos` z), else 0, and small_control =
//!   (4 + mean_i tol(u_i, margin 1, quadratic, value 0))/5 from the action as
//!   given (clipping to [−1, 1] first changes nothing: the term is 0 for |u| ≥ 1).
//! * State observation (15): `position` = qpos[1..] (root x dropped) = 6,
//!   `velocity` = qvel = 7, `touch` = log1p([touch_toe, touch_heel]) = 2. The
//!   touch sensors lag one physics step, as in dm_control.

use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::randomizers::{JointRandomizer, Sampler};
use super::TaskLogic;
use crate::error::EnvError;
use crate::rewards::{Sigmoid, Tolerance};
use crate::task::Task;

const TASK: Task = Task::HopperStand;
const STAND_HEIGHT: f64 = 0.6;

/// Hopper stand logic.
#[derive(Debug)]
pub(crate) struct HopperStand {
    joints: JointRandomizer,
    torso: usize,
    foot: usize,
    touch_toe: usize,
    touch_heel: usize,
    standing: Tolerance,
    small_control: Tolerance,
}

impl HopperStand {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        Ok(Self {
            joints: JointRandomizer::new(p),
            torso: p.id(TASK, MjtObjBase::mjOBJ_BODY, "body", "torso")?,
            foot: p.id(TASK, MjtObjBase::mjOBJ_BODY, "body", "foot")?,
            touch_toe: p.sensor(TASK, "touch_toe")?.0,
            touch_heel: p.sensor(TASK, "touch_heel")?.0,
            standing: Tolerance::new((STAND_HEIGHT, 2.0), 0.0, Sigmoid::Gaussian, 0.1)?,
            small_control: Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0)?,
        })
    }
}

impl TaskLogic for HopperStand {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        self.joints.apply(p, rng);
        Ok(())
    }

    fn reward(&self, p: &Physics) -> f64 {
        let d = p.data();
        let height = d.xipos()[self.torso][2] - d.xipos()[self.foot][2];
        let standing = self.standing.eval(height);
        let ctrl = d.ctrl();
        let mut sum = 0.0;
        for &u in ctrl {
            sum += self.small_control.eval(u);
        }
        let small_control = (sum / ctrl.len() as f64 + 4.0) / 5.0;
        standing * small_control
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let d = p.data();
        out.extend_from_slice(&d.qpos()[1..]);
        out.extend_from_slice(d.qvel());
        let s = d.sensordata();
        out.push(s[self.touch_toe].ln_1p());
        out.push(s[self.touch_heel].ln_1p());
    }
}
