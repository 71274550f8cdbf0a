//! The environment interface: [`Env`], its [`EnvSpec`], and the [`TimeStep`] it returns.
//!
//! This module links nothing: agents and wrappers depend on it without MuJoCo.

use crate::error::EnvError;

/// Shape of a channels-first u8 image observation: one rendered RGB frame
/// (`[3, height, width]`) or a stack of k (`[3k, height, width]`). The one
/// shape type of the workspace: environments declare it, encoders are built
/// for it (rlatte-encoder re-exports it), datasets and replays store it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PixelShape {
    /// Number of channels (3 for one RGB frame, `3 * k` for a stack of k frames).
    pub channels: usize,
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
}

/// Channels per rendered frame (RGB).
pub const FRAME_CHANNELS: usize = 3;

impl PixelShape {
    /// `[3 · frames, height, width]`: `frames` stacked RGB frames.
    pub fn frames(frames: usize, height: usize, width: usize) -> Self {
        Self {
            channels: FRAME_CHANNELS * frames,
            height,
            width,
        }
    }

    /// Number of bytes of one observation of this shape.
    pub fn len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// True when the shape holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What an environment accepts and returns.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSpec {
    /// Task name, e.g. `cartpole_swingup`.
    pub name: String,
    /// Lower bound of each action dimension.
    pub action_low: Vec<f32>,
    /// Upper bound of each action dimension.
    pub action_high: Vec<f32>,
    /// Length of the flattened state observation.
    pub state_dim: usize,
    /// Shape of the pixel observation, when the environment renders.
    pub pixels: Option<PixelShape>,
    /// Control steps before the episode is truncated.
    pub max_episode_steps: usize,
    /// Control timestep in seconds (physics steps per control step × physics timestep).
    pub control_timestep: f64,
}

impl EnvSpec {
    /// Number of action dimensions.
    pub fn action_dim(&self) -> usize {
        self.action_low.len()
    }

    /// `Err(EpisodeTooLong)` when an episode has run `steps` agent steps, more
    /// than `max_episode_steps` (0: no limit), without ending: the one check
    /// of the episode runner and of SAC's and Dreamer's training loops.
    pub fn check_episode_length(&self, steps: usize) -> Result<(), EnvError> {
        let max = self.max_episode_steps;
        if max > 0 && steps > max {
            return Err(EnvError::EpisodeTooLong {
                env: self.name.clone(),
                steps,
                max,
            });
        }
        Ok(())
    }

    /// Map an agent's action in [−1, 1]ᵈ (values outside are clamped) to the
    /// spec's bounds, affinely per dimension: −1 → low, 1 → high.
    pub fn action_from_unit(&self, unit: &[f32]) -> Vec<f32> {
        unit.iter()
            .zip(self.action_low.iter().zip(&self.action_high))
            .map(|(&x, (&lo, &hi))| lo + 0.5 * (x.clamp(-1.0, 1.0) + 1.0) * (hi - lo))
            .collect()
    }
}

/// One observation: the flattened state and, when the environment renders, pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The task's state observation, flattened in dm_control's key order.
    pub state: Vec<f32>,
    /// Channels-first u8 pixels (`spec().pixels` gives the shape), when rendering is on.
    pub pixels: Option<Vec<u8>>,
}

/// What `reset` and `step` return.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeStep {
    /// Observation after the reset or step.
    pub observation: Observation,
    /// Reward of the step (0 after a reset).
    pub reward: f64,
    /// The episode reached a terminal state: do not bootstrap. Never true for DMC tasks.
    pub terminated: bool,
    /// The episode was cut by the time limit: bootstrap from the next state.
    pub truncated: bool,
}

impl TimeStep {
    /// True when the episode is over, by termination or truncation.
    pub fn is_last(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A reinforcement-learning environment with continuous actions.
pub trait Env {
    /// What this environment accepts and returns.
    fn spec(&self) -> &EnvSpec;

    /// Start a new episode; the same seed gives the same initial state.
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError>;

    /// Apply one action. Wrong length or a non-finite value is an error; finite
    /// out-of-range values are clipped to the spec's bounds.
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError>;

    /// Turn pixel rendering on or off for the following `reset`/`step` calls
    /// (wrappers such as action repeat render only the last sub-step). When
    /// off, `observation.pixels` is `None` and nothing is drawn. Environments
    /// that never render ignore it.
    fn set_render(&mut self, _on: bool) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_actions_map_affinely_onto_the_bounds_and_clamp() {
        let spec = EnvSpec {
            name: "t".into(),
            action_low: vec![-1.0, 0.0],
            action_high: vec![1.0, 4.0],
            state_dim: 1,
            pixels: None,
            max_episode_steps: 1,
            control_timestep: 0.01,
        };
        assert_eq!(spec.action_from_unit(&[0.5, -1.0]), vec![0.5, 0.0]);
        assert_eq!(spec.action_from_unit(&[0.0, 0.5]), vec![0.0, 3.0]);
        assert_eq!(spec.action_from_unit(&[-3.0, 2.0]), vec![-1.0, 4.0]);
    }
}
