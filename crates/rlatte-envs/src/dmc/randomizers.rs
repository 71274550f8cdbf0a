//! Initial-state randomisation shared by the tasks: dm_control's
//! `randomize_limited_and_rotational_joints` (`suite/utils/randomizers.py`)
//! and the random draws, from a ChaCha8 stream.
//!
//! The draws follow dm_control's order and formulas (`uniform(lo, hi) =
//! lo + (hi - lo) * U[0, 1)`), but from rand_chacha rather than numpy's
//! Mersenne Twister: the same seed does not give dm_control's numbers.

use mujoco_rs::mujoco_c::mjtJoint;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::physics::Physics;

/// numpy's `uniform(lo, hi)`.
pub fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.gen::<f64>()
}

/// numpy's `randn()`.
pub fn randn(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// What the randomiser needs of one joint.
#[derive(Debug, Clone, Copy)]
struct JointInfo {
    kind: mjtJoint,
    limited: bool,
    range: [f64; 2],
    qposadr: usize,
}

/// The model's joints, read once, for [`JointRandomizer::apply`].
#[derive(Debug, Clone)]
pub struct JointRandomizer {
    joints: Vec<JointInfo>,
}

impl JointRandomizer {
    /// Read the joint table of `physics`' model.
    pub fn new(physics: &Physics) -> Self {
        let m = physics.model();
        let joints = (0..m.ffi().njnt as usize)
            .map(|j| JointInfo {
                kind: m.jnt_type()[j],
                limited: m.jnt_limited()[j],
                range: m.jnt_range()[j],
                qposadr: m.jnt_qposadr()[j] as usize,
            })
            .collect();
        Self { joints }
    }

    /// Randomise qpos in joint order: limited hinges and slides uniform in
    /// their range, limited balls a random rotation of at most the range's
    /// upper bound, unlimited hinges uniform in `[-pi, pi]`, unlimited balls
    /// uniform on the unit 3-sphere, free joints' quaternion from
    /// `rand(4)` normalised (dm_control's documented quirk); unlimited slides
    /// and free joints' positions are left as they are.
    pub fn apply(&self, physics: &mut Physics, rng: &mut ChaCha8Rng) {
        let qpos = physics.data_mut().qpos_mut();
        for j in &self.joints {
            let a = j.qposadr;
            match (j.kind, j.limited) {
                (mjtJoint::mjJNT_HINGE | mjtJoint::mjJNT_SLIDE, true) => {
                    qpos[a] = uniform(rng, j.range[0], j.range[1]);
                }
                (mjtJoint::mjJNT_BALL, true) => {
                    let axis = [randn(rng), randn(rng), randn(rng)];
                    let norm = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
                    let angle = rng.gen::<f64>() * j.range[1];
                    let (s, c) = (0.5 * angle).sin_cos();
                    qpos[a] = c;
                    for (q, x) in qpos[a + 1..a + 4].iter_mut().zip(axis) {
                        *q = x / norm * s;
                    }
                }
                (mjtJoint::mjJNT_HINGE, false) => {
                    qpos[a] = uniform(rng, -std::f64::consts::PI, std::f64::consts::PI);
                }
                (mjtJoint::mjJNT_BALL, false) => {
                    let q = [randn(rng), randn(rng), randn(rng), randn(rng)];
                    normalise_into(&q, &mut qpos[a..a + 4]);
                }
                (mjtJoint::mjJNT_FREE, false) => {
                    let q = [
                        rng.gen::<f64>(),
                        rng.gen::<f64>(),
                        rng.gen::<f64>(),
                        rng.gen::<f64>(),
                    ];
                    normalise_into(&q, &mut qpos[a + 3..a + 7]);
                }
                _ => {}
            }
        }
    }

    /// `(qposadr, lower, upper)` of every limited hinge or slide joint, in joint order.
    pub fn limited_ranges(&self) -> Vec<(usize, f64, f64)> {
        self.joints
            .iter()
            .filter(|j| {
                j.limited && matches!(j.kind, mjtJoint::mjJNT_HINGE | mjtJoint::mjJNT_SLIDE)
            })
            .map(|j| (j.qposadr, j.range[0], j.range[1]))
            .collect()
    }
}

fn normalise_into(q: &[f64; 4], out: &mut [f64]) {
    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    for (o, x) in out.iter_mut().zip(q) {
        *o = x / norm;
    }
}
