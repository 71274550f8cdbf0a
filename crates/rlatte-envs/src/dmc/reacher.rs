//! `reacher_easy` (dm_control `reacher.easy`, `suite/reacher.py`).
//!
//! * Physics: Euler, timestep 0.02 s, 1 physics step per control step, 1000 steps.
//! * Fixed model edit: the target geom's radius is 0.05 (`_BIG_TARGET`).
//! * Reset: `randomize_limited_and_rotational_joints` (shoulder uniform in
//!   [−π, π], wrist uniform in its range), then the target — the one
//!   randomised model value — at angle φ ~ U(0, 2π), radius r ~ U(0.05, 0.20):
//!   `geom_pos[target] = (r sin φ, r cos φ)`.
//! * Reward: 1 if the finger-to-target distance ≤ target radius + finger
//!   radius, else 0 (tolerance with zero margin).
//! * State observation (6): `position` = qpos = 2, `to_target` = target xy −
//!   finger xy (geom positions) = 2, `velocity` = qvel = 2.

use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::randomizers::{JointRandomizer, Sampler};
use super::TaskLogic;
use crate::error::EnvError;
use crate::rewards::{Sigmoid, Tolerance};
use crate::state::ModelValues;
use crate::task::Task;

const TASK: Task = Task::ReacherEasy;
const TARGET_SIZE: f64 = 0.05;

/// Reacher easy logic.
#[derive(Debug)]
pub(crate) struct ReacherEasy {
    joints: JointRandomizer,
    target: usize,
    finger: usize,
    reached: Tolerance,
}

impl ReacherEasy {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        let target = p.id(TASK, MjtObjBase::mjOBJ_GEOM, "geom", "target")?;
        let finger = p.id(TASK, MjtObjBase::mjOBJ_GEOM, "geom", "finger")?;
        p.model_values_mut().geom_size_mut()[target][0] = TARGET_SIZE;
        let radii = TARGET_SIZE + p.model().geom_size()[finger][0];
        Ok(Self {
            joints: JointRandomizer::new(p),
            target,
            finger,
            reached: Tolerance::new((0.0, radii), 0.0, Sigmoid::Gaussian, 0.1)?,
        })
    }
}

impl TaskLogic for ReacherEasy {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        p.model_values_mut().geom_size_mut()[self.target][0] = TARGET_SIZE;
        self.joints.apply(p, rng);
        let angle = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
        let radius = rng.uniform(0.05, 0.20);
        let pos = &mut p.model_values_mut().geom_pos_mut()[self.target];
        pos[0] = radius * angle.sin();
        pos[1] = radius * angle.cos();
        Ok(())
    }

    fn reward(&self, p: &Physics) -> f64 {
        let g = p.data().geom_xpos();
        let dx = g[self.target][0] - g[self.finger][0];
        let dy = g[self.target][1] - g[self.finger][1];
        self.reached.eval((dx * dx + dy * dy).sqrt())
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let d = p.data();
        out.extend_from_slice(d.qpos());
        let g = d.geom_xpos();
        out.push(g[self.target][0] - g[self.finger][0]);
        out.push(g[self.target][1] - g[self.finger][1]);
        out.extend_from_slice(d.qvel());
    }

    fn model_values(&self, p: &Physics) -> ModelValues {
        let pos = p.model().geom_pos()[self.target];
        ModelValues {
            target_xy: Some([pos[0], pos[1]]),
        }
    }

    fn set_model_values(&mut self, p: &mut Physics, v: &ModelValues) -> Result<(), EnvError> {
        let xy = v
            .target_xy
            .ok_or_else(|| EnvError::InvalidState(format!("{TASK} needs model.target_xy")))?;
        let pos = &mut p.model_values_mut().geom_pos_mut()[self.target];
        pos[0] = xy[0];
        pos[1] = xy[1];
        Ok(())
    }
}
