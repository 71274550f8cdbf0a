//! [`ActionRepeat`]: apply each agent action for k control steps, summing the rewards.

use crate::env::{Env, EnvSpec, TimeStep};
use crate::error::EnvError;

/// Repeats every action `repeat` times on the inner environment.
///
/// The rewards of the sub-steps are summed; the repeat stops early when the episode ends
/// (terminated or truncated), and the returned step carries that flag. Pixels are drawn once per
/// agent step: the inner environment's rendering is switched off ([`Env::set_render`]) for every
/// sub-step except the last one, and for the sub-step that reaches the inner time limit (known from
/// the inner spec's `max_episode_steps`), so an episode cut by the time limit still ends with a
/// frame. An inner episode that *terminates* on a sub-step without a frame cannot be given one:
/// that is an error (DMC tasks never terminate).
#[derive(Debug)]
pub struct ActionRepeat<E> {
    inner: E,
    repeat: usize,
    spec: EnvSpec,
    /// Inner control steps since the last reset.
    inner_steps: usize,
    /// Whether the caller wants pixels at all (an outer wrapper may switch them off).
    render: bool,
}

impl<E: Env> ActionRepeat<E> {
    /// Wraps `inner`; `repeat` must be at least 1.
    ///
    /// The wrapper's spec has `max_episode_steps = ceil(inner / repeat)` and
    /// `control_timestep = inner * repeat`.
    pub fn new(inner: E, repeat: usize) -> Result<Self, EnvError> {
        if repeat == 0 {
            return Err(EnvError::InvalidArgument(
                "action repeat must be at least 1".into(),
            ));
        }
        let mut spec = inner.spec().clone();
        spec.max_episode_steps = spec.max_episode_steps.div_ceil(repeat);
        spec.control_timestep *= repeat as f64;
        Ok(Self {
            inner,
            repeat,
            spec,
            inner_steps: 0,
            render: true,
        })
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, mutably.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }

    /// Unwraps the inner environment.
    pub fn into_inner(self) -> E {
        self.inner
    }

    /// The number of inner steps per agent step.
    pub fn repeat(&self) -> usize {
        self.repeat
    }
}

impl<E: Env> Env for ActionRepeat<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.inner.set_render(self.render);
        self.inner_steps = 0;
        self.inner.reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let wants_pixels = self.render && self.inner.spec().pixels.is_some();
        let limit = self.inner.spec().max_episode_steps;
        let mut reward = 0.0;
        for i in 0..self.repeat {
            let last_sub_step = i + 1 == self.repeat;
            let reaches_limit = limit > 0 && self.inner_steps + 1 >= limit;
            let render = self.render && (last_sub_step || reaches_limit);
            self.inner.set_render(render);
            let step = self.inner.step(action);
            self.inner.set_render(self.render);
            let mut step = step?;
            self.inner_steps += 1;
            reward += step.reward;
            if last_sub_step || step.is_last() {
                if wants_pixels && !render {
                    return Err(EnvError::Other(format!(
                        "the inner episode terminated on sub-step {} of {} before the frame of \
                         this agent step was drawn; ActionRepeat renders only the last sub-step",
                        i + 1,
                        self.repeat
                    )));
                }
                step.reward = reward;
                return Ok(step);
            }
        }
        unreachable!("the last sub-step always returns")
    }

    fn set_render(&mut self, on: bool) {
        self.render = on;
        self.inner.set_render(on)
    }
}
