//! Initial-state randomisation shared by the tasks: dm_control's
//! `randomize_limited_and_rotational_joints` (`suite/utils/randomizers.py`)
//! and the random draws, from a ChaCha8 stream or from a recording.
//!
//! The draws follow dm_control's order and formulas (`uniform(lo, hi) =
//! lo + (hi - lo) * U[0, 1)`), but from rand_chacha rather than numpy's
//! Mersenne Twister: the same seed does not give dm_control's numbers. For
//! fidelity tests, [`Sampler::replay`] hands out numbers numpy drew inside
//! dm_control instead, and checks that the task asks for the same kind of
//! draw (and the same bounds) in the same order.

use mujoco_rs::mujoco_c::mjtJoint;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::physics::Physics;
use crate::error::EnvError;

/// One random number a task drew at reset, as recorded from dm_control.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Draw {
    /// `uniform(low, high)`: `[low, high, value]`.
    #[serde(rename = "u")]
    Uniform([f64; 3]),
    /// `randn()`: a standard normal value.
    #[serde(rename = "n")]
    Normal(f64),
    /// `rand()`: a value in `[0, 1)`.
    #[serde(rename = "r")]
    Rand(f64),
}

enum Source {
    Seeded(Box<ChaCha8Rng>),
    Replay { draws: Vec<Draw>, next: usize },
}

/// Where a reset's random numbers come from.
pub struct Sampler {
    source: Source,
    error: Option<String>,
}

impl Sampler {
    /// A ChaCha8 stream seeded with `seed`.
    pub fn seeded(seed: u64) -> Self {
        Self {
            source: Source::Seeded(Box::new(ChaCha8Rng::seed_from_u64(seed))),
            error: None,
        }
    }

    /// Hand out `draws` in order.
    pub fn replay(draws: Vec<Draw>) -> Self {
        Self {
            source: Source::Replay { draws, next: 0 },
            error: None,
        }
    }

    fn next_recorded(&mut self, want: &str) -> Option<Draw> {
        let Source::Replay { draws, next } = &mut self.source else {
            return None;
        };
        let d = draws.get(*next).copied();
        if d.is_none() && self.error.is_none() {
            self.error = Some(format!(
                "the task asked for draw {} ({want}), only {} recorded",
                *next + 1,
                draws.len()
            ));
        }
        *next += 1;
        d
    }

    fn mismatch(&mut self, want: String, got: Draw) -> f64 {
        if self.error.is_none() {
            self.error = Some(format!(
                "the task asked for {want}, the recording has {got:?}"
            ));
        }
        f64::NAN
    }

    /// numpy's `uniform(lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        if let Source::Seeded(rng) = &mut self.source {
            return lo + (hi - lo) * rng.gen::<f64>();
        }
        match self.next_recorded("uniform") {
            Some(Draw::Uniform([l, h, v])) if l == lo && h == hi => v,
            Some(d) => self.mismatch(format!("uniform({lo}, {hi})"), d),
            None => f64::NAN,
        }
    }

    /// numpy's `randn()`.
    pub fn randn(&mut self) -> f64 {
        if let Source::Seeded(rng) = &mut self.source {
            return rng.sample(StandardNormal);
        }
        match self.next_recorded("randn") {
            Some(Draw::Normal(v)) => v,
            Some(d) => self.mismatch("randn()".into(), d),
            None => f64::NAN,
        }
    }

    /// numpy's `rand()`.
    pub fn rand(&mut self) -> f64 {
        if let Source::Seeded(rng) = &mut self.source {
            return rng.gen::<f64>();
        }
        match self.next_recorded("rand") {
            Some(Draw::Rand(v)) => v,
            Some(d) => self.mismatch("rand()".into(), d),
            None => f64::NAN,
        }
    }

    /// After a reset: an error if a replay did not match the task's draws
    /// (wrong kind, bounds or count, or draws left over).
    pub fn finish(&self) -> Result<(), EnvError> {
        if let Some(e) = &self.error {
            return Err(EnvError::InvalidArgument(format!("draw replay: {e}")));
        }
        if let Source::Replay { draws, next } = &self.source {
            if *next != draws.len() {
                return Err(EnvError::InvalidArgument(format!(
                    "draw replay: the task used {next} of {} recorded draws",
                    draws.len()
                )));
            }
        }
        Ok(())
    }

    /// True once a replay went wrong (tasks that loop on draws stop early).
    pub fn failed(&self) -> bool {
        self.error.is_some()
    }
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
    pub fn apply(&self, physics: &mut Physics, rng: &mut Sampler) {
        let qpos = physics.data_mut().qpos_mut();
        for j in &self.joints {
            let a = j.qposadr;
            match (j.kind, j.limited) {
                (mjtJoint::mjJNT_HINGE | mjtJoint::mjJNT_SLIDE, true) => {
                    qpos[a] = rng.uniform(j.range[0], j.range[1]);
                }
                (mjtJoint::mjJNT_BALL, true) => {
                    let axis = [rng.randn(), rng.randn(), rng.randn()];
                    let norm = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
                    let angle = rng.rand() * j.range[1];
                    let (s, c) = (0.5 * angle).sin_cos();
                    qpos[a] = c;
                    for (q, x) in qpos[a + 1..a + 4].iter_mut().zip(axis) {
                        *q = x / norm * s;
                    }
                }
                (mjtJoint::mjJNT_HINGE, false) => {
                    qpos[a] = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
                }
                (mjtJoint::mjJNT_BALL, false) => {
                    let q = [rng.randn(), rng.randn(), rng.randn(), rng.randn()];
                    normalise_into(&q, &mut qpos[a..a + 4]);
                }
                (mjtJoint::mjJNT_FREE, false) => {
                    let q = [rng.rand(), rng.rand(), rng.rand(), rng.rand()];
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
