//! The one episode runner: [`Episode`] steps a policy through one episode of
//! any [`Env`], showing it the observation it acts on ([`PolicyObs`]: the
//! state, or the last k frames stacked by the shared
//! [`FrameStacker`], each optionally area-resized
//! first), mapping its [−1, 1] actions to the env's bounds, summing the
//! reward, and refusing an episode that runs past the spec's
//! `max_episode_steps` without ending ([`EnvError::EpisodeTooLong`]).
//! [`run_episode`] is the loop for a policy given as a closure.
//!
//! SAC's and Dreamer's evaluations, `rlatte eval`/`attention`/`collect` and
//! behaviour cloning's environment evaluation all run their episodes
//! through it, so they see the same observations and stop at the same step.

use std::borrow::Cow;

use crate::env::{Env, EnvSpec, PixelShape, TimeStep};
use crate::error::EnvError;
use crate::frame_stacker::FrameStacker;
use crate::wrappers::image_ops;

/// What a policy observes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observe {
    /// The flattened state observation.
    State,
    /// The last `frames` rendered frames, oldest first, each area-resized to
    /// `resize = (height, width)` first when given.
    Pixels {
        /// Frames per observation (1: the frame itself).
        frames: usize,
        /// Resize each rendered frame to this (height, width) before stacking.
        resize: Option<(usize, usize)>,
    },
}

/// The observation a policy acts on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PolicyObs<'a> {
    /// The state observation.
    State(&'a [f32]),
    /// The stacked frames, channels-first u8 (`[3k, h, w]` for RGB).
    Pixels(&'a [u8]),
}

/// What a finished episode did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSummary {
    /// Sum of the rewards.
    pub episode_return: f64,
    /// Agent steps taken.
    pub steps: usize,
}

/// One episode in progress (the env is passed to each call, not held, so the
/// caller may use it between steps).
#[derive(Debug, Clone)]
pub struct Episode {
    spec: EnvSpec,
    resize: Option<(usize, usize)>,
    frame: Option<PixelShape>,
    stacker: Option<FrameStacker>,
    ts: TimeStep,
    steps: usize,
    episode_return: f64,
}

impl Episode {
    /// Reset `env` with `seed` and start observing it as `observe` says
    /// (turning rendering on for pixels).
    pub fn start(env: &mut dyn Env, seed: u64, observe: Observe) -> Result<Self, EnvError> {
        let (frame, resize, k) = match observe {
            Observe::State => (None, None, 0),
            Observe::Pixels { frames, resize } => {
                env.set_render(true);
                let f = env.spec().pixels.ok_or_else(|| {
                    EnvError::InvalidArgument(format!(
                        "the policy observes pixels but env `{}` renders none",
                        env.spec().name
                    ))
                })?;
                if resize.is_some_and(|(h, w)| h == 0 || w == 0) {
                    return Err(EnvError::InvalidArgument(format!(
                        "cannot resize frames to {resize:?}"
                    )));
                }
                (Some(f), resize, frames)
            }
        };
        let ts = env.reset(seed)?;
        let mut ep = Self {
            spec: env.spec().clone(),
            resize,
            frame,
            stacker: None,
            ts,
            steps: 0,
            episode_return: 0.0,
        };
        if let Some(f) = ep.frame {
            let first = agent_frame(&ep.ts, &ep.spec, f, resize)?;
            let len = match resize {
                Some((h, w)) => f.channels * h * w,
                None => f.len(),
            };
            let mut s = FrameStacker::new(k, len)?;
            s.reset(&first)?;
            ep.stacker = Some(s);
        }
        Ok(ep)
    }

    /// The observation to act on now.
    pub fn observation(&self) -> PolicyObs<'_> {
        match &self.stacker {
            Some(s) => PolicyObs::Pixels(s.as_slice()),
            None => PolicyObs::State(&self.ts.observation.state),
        }
    }

    /// The stacked frames, for pixel observations.
    pub fn stacked(&self) -> Option<&[u8]> {
        self.stacker.as_ref().map(FrameStacker::as_slice)
    }

    /// The latest time step (the reset's before the first step).
    pub fn time_step(&self) -> &TimeStep {
        &self.ts
    }

    /// The env's spec at the start of the episode.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Agent steps taken so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Sum of the rewards so far.
    pub fn episode_return(&self) -> f64 {
        self.episode_return
    }

    /// Whether the episode has ended (terminated or truncated).
    pub fn is_over(&self) -> bool {
        self.steps > 0 && self.ts.is_last()
    }

    /// What the episode did so far.
    pub fn summary(&self) -> EpisodeSummary {
        EpisodeSummary {
            episode_return: self.episode_return,
            steps: self.steps,
        }
    }

    /// Apply the policy's action `unit` (in [−1, 1]ᵈ, clamped) mapped to the
    /// env's bounds. Errors after the episode ended, and when it runs past
    /// `max_episode_steps` (when the spec sets one) without ending.
    pub fn step(&mut self, env: &mut dyn Env, unit: &[f32]) -> Result<&TimeStep, EnvError> {
        if self.is_over() {
            return Err(EnvError::NeedsReset("after the episode ended"));
        }
        self.ts = env.step(&self.spec.action_from_unit(unit))?;
        self.steps += 1;
        self.episode_return += self.ts.reward;
        if let Some(f) = self.frame {
            // the env's own frame is pushed as it is, without a copy, unless resized
            let px = agent_frame(&self.ts, &self.spec, f, self.resize)?;
            if let Some(s) = self.stacker.as_mut() {
                s.push(&px)?;
            }
        }
        if !self.ts.is_last() {
            self.spec.check_episode_length(self.steps)?;
        }
        Ok(&self.ts)
    }
}

/// The newest frame of `ts` as the policy sees it: borrowed from the time
/// step, or area-resized to `resize` when that differs from the render.
fn agent_frame<'t>(
    ts: &'t TimeStep,
    spec: &EnvSpec,
    f: PixelShape,
    resize: Option<(usize, usize)>,
) -> Result<Cow<'t, [u8]>, EnvError> {
    let px = match ts.observation.pixels.as_deref() {
        Some(p) if p.len() == f.len() => p,
        other => {
            return Err(EnvError::Other(format!(
                "env `{}` returned {} instead of its spec's {}x{}x{} frame (is rendering on?)",
                spec.name,
                other.map_or("no pixels".to_string(), |p| format!("{} bytes", p.len())),
                f.channels,
                f.height,
                f.width
            )))
        }
    };
    Ok(match resize {
        Some((h, w)) if (h, w) != (f.height, f.width) => Cow::Owned(image_ops::area_resize(
            px, f.channels, f.height, f.width, h, w,
        )?),
        _ => Cow::Borrowed(px),
    })
}

/// Run one episode of `env` from `seed`, the policy `act` choosing a
/// [−1, 1] action from each observation.
pub fn run_episode<E: From<EnvError>>(
    env: &mut dyn Env,
    seed: u64,
    observe: Observe,
    mut act: impl FnMut(PolicyObs<'_>) -> Result<Vec<f32>, E>,
) -> Result<EpisodeSummary, E> {
    let mut ep = Episode::start(env, seed, observe)?;
    while !ep.is_over() {
        let a = act(ep.observation())?;
        ep.step(env, &a)?;
    }
    Ok(ep.summary())
}
