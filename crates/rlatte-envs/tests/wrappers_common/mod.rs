//! A fake environment for the wrapper tests: counts steps and renders, returns known frames.
#![allow(dead_code)]

use rlatte_envs::{Env, EnvError, EnvSpec, Observation, PixelShape, TimeStep};

/// Frames are 3 × 2 × 2; frame t (t control steps after reset) is filled with the byte t.
pub const SHAPE: PixelShape = PixelShape {
    channels: 3,
    height: 2,
    width: 2,
};

/// Counts everything the wrappers do to it.
pub struct FakeEnv {
    pub spec: EnvSpec,
    pub t: usize,
    pub steps: usize,
    pub renders: usize,
    pub render_on: bool,
    /// Terminate (not truncate) when t reaches this.
    pub terminate_at: Option<usize>,
    /// Actions received, in order.
    pub actions: Vec<Vec<f32>>,
}

impl FakeEnv {
    pub fn new(max_episode_steps: usize) -> Self {
        Self {
            spec: EnvSpec {
                name: "fake".into(),
                action_low: vec![-1.0],
                action_high: vec![1.0],
                state_dim: 1,
                pixels: Some(SHAPE),
                max_episode_steps,
                control_timestep: 0.01,
            },
            t: 0,
            steps: 0,
            renders: 0,
            render_on: true,
            terminate_at: None,
            actions: Vec::new(),
        }
    }

    fn observe(&mut self) -> Observation {
        let pixels = self.render_on.then(|| {
            self.renders += 1;
            vec![self.t as u8; SHAPE.len()]
        });
        Observation {
            state: vec![self.t as f32],
            pixels,
        }
    }
}

impl Env for FakeEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, _seed: u64) -> Result<TimeStep, EnvError> {
        self.t = 0;
        Ok(TimeStep {
            observation: self.observe(),
            reward: 0.0,
            terminated: false,
            truncated: false,
        })
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        if self.t >= self.spec.max_episode_steps {
            return Err(EnvError::NeedsReset("after the episode ended"));
        }
        self.actions.push(action.to_vec());
        self.t += 1;
        self.steps += 1;
        let terminated = self.terminate_at == Some(self.t);
        let truncated = !terminated && self.t >= self.spec.max_episode_steps;
        // Reward t, so sums say which sub-steps ran.
        Ok(TimeStep {
            observation: self.observe(),
            reward: self.t as f64,
            terminated,
            truncated,
        })
    }

    fn set_render(&mut self, on: bool) {
        self.render_on = on;
    }
}
