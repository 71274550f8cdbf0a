//! A tiny deterministic 1-D point-mass env for the training-loop tests:
//! state `[x]`, action `a ∈ [−1, 1]` moves `x` by `0.2·a`, reward `−|x|`,
//! truncated after `max_steps`, starting at |x| ∈ [0.8, 1.5); optionally renders a 3×16×16 frame with a
//! bright column at `x`, and can emit a NaN reward after some steps.

#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_envs::{Env, EnvError, EnvSpec, Observation, PixelShape, TimeStep};

pub struct PointMass {
    spec: EnvSpec,
    x: f32,
    t: usize,
    total_steps: u64,
    pub nan_after: Option<u64>,
}

pub const SIDE: usize = 16;

impl PointMass {
    pub fn new(max_steps: usize, render: bool) -> Self {
        Self {
            spec: EnvSpec {
                name: "point_mass_1d".into(),
                action_low: vec![-1.0],
                action_high: vec![1.0],
                state_dim: 1,
                pixels: render.then_some(PixelShape {
                    channels: 3,
                    height: SIDE,
                    width: SIDE,
                }),
                max_episode_steps: max_steps,
                control_timestep: 0.1,
            },
            x: 0.0,
            t: 0,
            total_steps: 0,
            nan_after: None,
        }
    }

    fn obs(&self) -> Observation {
        let pixels = self.spec.pixels.map(|p| {
            let mut img = vec![0u8; p.len()];
            let col = (((self.x + 2.0) / 4.0) * (SIDE as f32 - 1.0))
                .round()
                .clamp(0.0, SIDE as f32 - 1.0) as usize;
            for c in 0..3 {
                for y in 0..SIDE {
                    img[(c * SIDE + y) * SIDE + col] = 255;
                    img[(c * SIDE + y) * SIDE + SIDE / 2] = 60;
                }
            }
            img
        });
        Observation {
            state: vec![self.x],
            pixels,
        }
    }
}

impl Env for PointMass {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Start away from the target so that random actions score badly.
        let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        self.x = side * rng.gen_range(0.8..1.5);
        self.t = 0;
        Ok(TimeStep {
            observation: self.obs(),
            reward: 0.0,
            terminated: false,
            truncated: false,
        })
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        if action.len() != 1 {
            return Err(EnvError::ActionLength {
                expected: 1,
                got: action.len(),
            });
        }
        if !action[0].is_finite() {
            return Err(EnvError::NonFiniteAction {
                index: 0,
                value: action[0],
            });
        }
        if self.t >= self.spec.max_episode_steps {
            return Err(EnvError::NeedsReset("after the episode ended"));
        }
        self.x = (self.x + 0.2 * action[0].clamp(-1.0, 1.0)).clamp(-2.0, 2.0);
        self.t += 1;
        self.total_steps += 1;
        let mut reward = -(self.x.abs() as f64);
        if self.nan_after.is_some_and(|n| self.total_steps > n) {
            reward = f64::NAN;
        }
        Ok(TimeStep {
            observation: self.obs(),
            reward,
            terminated: false,
            truncated: self.t >= self.spec.max_episode_steps,
        })
    }
}

/// Mean return of uniformly random actions over `episodes`.
pub fn random_returns(episodes: u64, max_steps: usize) -> Vec<f64> {
    let mut env = PointMass::new(max_steps, false);
    let mut rng = ChaCha8Rng::seed_from_u64(12345);
    (0..episodes)
        .map(|e| {
            env.reset(1000 + e).unwrap();
            let mut ret = 0.0;
            loop {
                let ts = env.step(&[rng.gen_range(-1.0..=1.0)]).unwrap();
                ret += ts.reward;
                if ts.is_last() {
                    break ret;
                }
            }
        })
        .collect()
}
