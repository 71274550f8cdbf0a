//! `cheetah_run` (dm_control `cheetah.run`, `suite/cheetah.py`).
//!
//! * Physics: Euler, timestep 0.01 s, 1 physics step per control step, 1000 steps.
//! * Reset: every limited joint uniform in its range (in joint order), then
//!   200 physics steps (dm_control's legacy stepping, zero control) to let the
//!   model settle, then time reset to 0.
//! * Reward: tol(v_x, (10, ∞), margin 10, linear, value 0) with v_x the torso
//!   subtree's linear velocity (sensor `torso_subtreelinvel`).
//! * State observation (17): `position` = qpos[1..] (root x dropped) = 8,
//!   `velocity` = qvel = 9.

use super::physics::Physics;
use super::randomizers::{JointRandomizer, Sampler};
use super::TaskLogic;
use crate::error::EnvError;
use crate::rewards::{Sigmoid, Tolerance};
use crate::task::Task;

const TASK: Task = Task::CheetahRun;
const RUN_SPEED: f64 = 10.0;
const SETTLE_STEPS: usize = 200;

/// Cheetah run logic.
#[derive(Debug)]
pub(crate) struct CheetahRun {
    limited: Vec<(usize, f64, f64)>,
    subtreelinvel: usize,
    speed: Tolerance,
}

impl CheetahRun {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        let m = p.model();
        if m.ffi().nq != m.ffi().njnt {
            return Err(EnvError::Other(format!(
                "{TASK}: the model must have one qpos per joint (nq {}, njnt {})",
                m.ffi().nq,
                m.ffi().njnt
            )));
        }
        Ok(Self {
            limited: JointRandomizer::new(p).limited_ranges(),
            subtreelinvel: p.sensor(TASK, "torso_subtreelinvel")?.0,
            speed: Tolerance::new((RUN_SPEED, f64::INFINITY), RUN_SPEED, Sigmoid::Linear, 0.0)?,
        })
    }
}

impl TaskLogic for CheetahRun {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        for &(adr, lo, hi) in &self.limited {
            p.data_mut().qpos_mut()[adr] = rng.uniform(lo, hi);
        }
        p.step(SETTLE_STEPS)?;
        p.data_mut().set_time(0.0);
        Ok(())
    }

    fn reward(&self, p: &Physics) -> f64 {
        self.speed.eval(p.data().sensordata()[self.subtreelinvel])
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let d = p.data();
        out.extend_from_slice(&d.qpos()[1..]);
        out.extend_from_slice(d.qvel());
    }
}
