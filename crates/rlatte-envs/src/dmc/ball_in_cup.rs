//! `ball_in_cup_catch` (dm_control `ball_in_cup.catch`, `suite/ball_in_cup.py`).
//!
//! * Physics: Euler, timestep 0.002 s, 10 physics steps per control step, 1000 steps.
//! * Reset: ball x ~ U(−0.2, 0.2), ball z ~ U(0.2, 0.5), then a forward pass,
//!   redrawn while the ball touches anything (at most 10000 attempts, else an
//!   error; dm_control loops without a bound).
//! * Reward: 1 if the ball lies entirely inside the cup's `target` box site
//!   (|target − ball| < target half-size − ball radius in x and z), else 0.
//! * State observation (8): `position` = qpos = [cup x, cup z, ball x, ball z],
//!   `velocity` = qvel = 4.

use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::randomizers::Sampler;
use super::TaskLogic;
use crate::error::EnvError;
use crate::task::Task;

const TASK: Task = Task::BallInCupCatch;
const MAX_ATTEMPTS: usize = 10_000;

/// Ball-in-cup catch logic.
#[derive(Debug)]
pub(crate) struct BallInCupCatch {
    ball_x: usize,
    ball_z: usize,
    target_site: usize,
    ball_body: usize,
    ball_geom: usize,
}

impl BallInCupCatch {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        let bx = p.id(TASK, MjtObjBase::mjOBJ_JOINT, "joint", "ball_x")?;
        let bz = p.id(TASK, MjtObjBase::mjOBJ_JOINT, "joint", "ball_z")?;
        Ok(Self {
            ball_x: p.model().jnt_qposadr()[bx] as usize,
            ball_z: p.model().jnt_qposadr()[bz] as usize,
            target_site: p.id(TASK, MjtObjBase::mjOBJ_SITE, "site", "target")?,
            ball_body: p.id(TASK, MjtObjBase::mjOBJ_BODY, "body", "ball")?,
            ball_geom: p.id(TASK, MjtObjBase::mjOBJ_GEOM, "geom", "ball")?,
        })
    }
}

impl TaskLogic for BallInCupCatch {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        for _ in 0..MAX_ATTEMPTS {
            let x = rng.uniform(-0.2, 0.2);
            let z = rng.uniform(0.2, 0.5);
            p.data_mut().qpos_mut()[self.ball_x] = x;
            p.data_mut().qpos_mut()[self.ball_z] = z;
            p.forward()?;
            if p.ncon() == 0 || rng.failed() {
                return Ok(());
            }
        }
        Err(EnvError::Other(format!(
            "{TASK}: no collision-free ball position after {MAX_ATTEMPTS} attempts"
        )))
    }

    fn reward(&self, p: &Physics) -> f64 {
        let d = p.data();
        let m = p.model();
        let target = d.site_xpos()[self.target_site];
        let ball = d.xpos()[self.ball_body];
        let size = m.site_size()[self.target_site];
        let ball_size = m.geom_size()[self.ball_geom][0];
        let inside_x = (target[0] - ball[0]).abs() < size[0] - ball_size;
        let inside_z = (target[2] - ball[2]).abs() < size[2] - ball_size;
        if inside_x && inside_z {
            1.0
        } else {
            0.0
        }
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let d = p.data();
        out.extend_from_slice(d.qpos());
        out.extend_from_slice(d.qvel());
    }
}
