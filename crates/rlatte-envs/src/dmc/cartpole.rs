//! `cartpole_swingup` (dm_control `cartpole.swingup`, `suite/cartpole.py`).
//!
//! * Physics: RK4, timestep 0.01 s, 1 physics step per control step, 1000 steps.
//! * Reset: slider = 0.01·N, hinge = π + 0.01·N, qvel = 0.01·N (2 draws), in that order.
//! * Reward: `upright · small_control · small_velocity · centered` with
//!   upright = (cos θ + 1)/2 (pole `xmat.zz`), centered = (1 + tol(cart_x, margin 2))/2,
//!   small_control = (4 + tol(u, margin 1, quadratic, value 0))/5 from the action as given
//!   (clipping to [−1, 1] first changes nothing: the quadratic term is 0 for |u| ≥ 1),
//!   small_velocity = (1 + tol(ω, margin 5))/2.
//! * State observation (5): `position` = [cart_x, pole xmat.zz, pole xmat.xz],
//!   `velocity` = qvel = [cart velocity, pole angular velocity].

use mujoco_rs::prelude::MjtObjBase;

use super::physics::Physics;
use super::randomizers::Sampler;
use super::TaskLogic;
use crate::error::EnvError;
use crate::rewards::{Sigmoid, Tolerance};
use crate::task::Task;

const TASK: Task = Task::CartpoleSwingup;

/// Cartpole swing-up logic.
#[derive(Debug)]
pub(crate) struct CartpoleSwingup {
    slider_qpos: usize,
    hinge_qpos: usize,
    pole_body: usize,
    centered: Tolerance,
    small_control: Tolerance,
    small_velocity: Tolerance,
}

impl CartpoleSwingup {
    pub(crate) fn new(p: &mut Physics) -> Result<Self, EnvError> {
        let slider = p.id(TASK, MjtObjBase::mjOBJ_JOINT, "joint", "slider")?;
        let hinge = p.id(TASK, MjtObjBase::mjOBJ_JOINT, "joint", "hinge_1")?;
        let pole_body = p.id(TASK, MjtObjBase::mjOBJ_BODY, "body", "pole_1")?;
        let m = p.model();
        Ok(Self {
            slider_qpos: m.jnt_qposadr()[slider] as usize,
            hinge_qpos: m.jnt_qposadr()[hinge] as usize,
            pole_body,
            centered: Tolerance::with_margin(2.0)?,
            small_control: Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0)?,
            small_velocity: Tolerance::with_margin(5.0)?,
        })
    }
}

impl TaskLogic for CartpoleSwingup {
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError> {
        let slider = 0.01 * rng.randn();
        let hinge = std::f64::consts::PI + 0.01 * rng.randn();
        let d = p.data_mut();
        d.qpos_mut()[self.slider_qpos] = slider;
        d.qpos_mut()[self.hinge_qpos] = hinge;
        for v in d.qvel_mut() {
            *v = 0.01 * rng.randn();
        }
        Ok(())
    }

    fn reward(&self, p: &Physics) -> f64 {
        let d = p.data();
        let upright = (d.xmat()[self.pole_body][8] + 1.0) / 2.0;
        let centered = (1.0 + self.centered.eval(d.qpos()[self.slider_qpos])) / 2.0;
        let small_control = (4.0 + self.small_control.eval(d.ctrl()[0])) / 5.0;
        let small_velocity = d.qvel()[1..]
            .iter()
            .map(|&w| self.small_velocity.eval(w))
            .fold(f64::INFINITY, f64::min);
        let small_velocity = (1.0 + small_velocity) / 2.0;
        upright * small_control * small_velocity * centered
    }

    fn observation(&self, p: &Physics, out: &mut Vec<f64>) {
        let d = p.data();
        out.push(d.qpos()[self.slider_qpos]);
        let xmat = &d.xmat()[self.pole_body];
        out.push(xmat[8]);
        out.push(xmat[2]);
        out.extend_from_slice(d.qvel());
    }
}
