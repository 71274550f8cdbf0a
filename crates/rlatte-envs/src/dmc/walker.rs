//! `walker_walk` (dm_control `walker.walk`, `suite/walker.py`).
//!
//! * Physics: Euler, timestep 0.0025 s, 10 physics steps per control step, 1000 steps.
//! * Reset: `randomize_limited_and_rotational_joints` (limited hinges uniform
//!   in their range, the unlimited root rotation uniform in [−π, π], the root
//!   slides untouched), qvel 0.
//! * Reward: standing = tol(torso_z, (1.2, ∞), margin 0.6); upright =
//!   (1 + torso xmat.zz)/2; stand = (3·standing + upright)/4; move =
//!   tol(v_x, (1, ∞), margin 0.5, linear, value 0.5) with v_x the torso
//!   subtree's linear velocity (sensor `torso_subtreelinvel`); reward =
//!   stand·(5·move + 1)/6.
//! * State observation (24): `orientations` = [xmat.xx, xmat.xz] of bodies
//!   1..7 (torso, right thigh/leg/foot, left thigh/leg/foot) = 14, `height` =
//!   torso z = 1, `velocity` = qvel = 9.

use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::randomizers::{JointRandomizer, Sampler};
use super::TaskLogic;
use crate::error::EnvError;
use crate::rewards::{Sigmoid, Tolerance, DEFAULT_VALUE_AT_MARGIN};
use crate::task::Task;

const TASK: Task = Task::WalkerWalk;
const STAND_HEIGHT: f64 = 1.2;
const WALK_SPEED: f64 = 1.0;

/// Walker walk logic.
#[derive(Debug)]
pub(crate) struct WalkerWalk {
    joints: JointRandomizer,
    torso: usize,
    subtreelinvel: usize,
    standing: Tolerance,
    moving: Tolerance,
}

impl WalkerWalk {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        Ok(Self {
            joints: JointRandomizer::new(p),
            torso: p.id(TASK, MjtObjBase::mjOBJ_BODY, "body", "torso")?,
            subtreelinvel: p.sensor(TASK, "torso_subtreelinvel")?.0,
            standing: Tolerance::new(
                (STAND_HEIGHT, f64::INFINITY),
                STAND_HEIGHT / 2.0,
                Sigmoid::Gaussian,
                DEFAULT_VALUE_AT_MARGIN,
            )?,
            moving: Tolerance::new(
                (WALK_SPEED, f64::INFINITY),
                WALK_SPEED / 2.0,
                Sigmoid::Linear,
                0.5,
            )?,
        })
    }
}

impl TaskLogic for WalkerWalk {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        self.joints.apply(p, rng);
        Ok(())
    }

    fn reward(&self, p: &Physics) -> f64 {
        let d = p.data();
        let standing = self.standing.eval(d.xpos()[self.torso][2]);
        let upright = (1.0 + d.xmat()[self.torso][8]) / 2.0;
        let stand_reward = (3.0 * standing + upright) / 4.0;
        let move_reward = self.moving.eval(d.sensordata()[self.subtreelinvel]);
        stand_reward * (5.0 * move_reward + 1.0) / 6.0
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let d = p.data();
        for xmat in &d.xmat()[1..] {
            out.push(xmat[0]);
            out.push(xmat[2]);
        }
        out.push(d.xpos()[self.torso][2]);
        out.extend_from_slice(d.qvel());
    }
}
