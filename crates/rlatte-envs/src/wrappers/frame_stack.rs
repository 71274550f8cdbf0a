//! [`FrameStack`]: the last k frames, channels-first, oldest first, as an
//! [`Env`] wrapper over the shared [`FrameStacker`].

use crate::env::{Env, EnvSpec, PixelShape, TimeStep};
use crate::error::EnvError;
use crate::frame_stacker::FrameStacker;

/// Stacks the last `k` pixel frames along the channel axis: `[3k, h, w]`, oldest frame first.
///
/// At reset the stack is refilled with `k` copies of the first frame. The state observation is
/// passed through unchanged (the latest one). The inner environment must render.
#[derive(Debug)]
pub struct FrameStack<E> {
    inner: E,
    k: usize,
    frame: PixelShape,
    spec: EnvSpec,
    stacker: FrameStacker,
    started: bool,
}

impl<E: Env> FrameStack<E> {
    /// Wraps `inner`, whose spec must declare pixels; `k` must be at least 1.
    pub fn new(inner: E, k: usize) -> Result<Self, EnvError> {
        if k == 0 {
            return Err(EnvError::InvalidArgument("frame stack needs k >= 1".into()));
        }
        let frame = inner.spec().pixels.ok_or_else(|| {
            EnvError::InvalidArgument(format!(
                "frame stack needs pixels, but `{}` renders none (enable rendering)",
                inner.spec().name
            ))
        })?;
        let mut spec = inner.spec().clone();
        spec.pixels = Some(PixelShape {
            channels: frame.channels * k,
            ..frame
        });
        Ok(Self {
            inner,
            k,
            frame,
            spec,
            stacker: FrameStacker::new(k, frame.len())?,
            started: false,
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

    /// Number of stacked frames.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Takes the frame out of `step`, checks its size, and returns it.
    fn take_frame(&self, step: &mut TimeStep) -> Result<Vec<u8>, EnvError> {
        let frame = step.observation.pixels.take().ok_or_else(|| {
            EnvError::Other("frame stack: the inner environment returned no pixels".into())
        })?;
        if frame.len() != self.frame.len() {
            return Err(EnvError::Other(format!(
                "frame stack: inner frame has {} bytes, its spec says {:?} ({} bytes)",
                frame.len(),
                self.frame,
                self.frame.len()
            )));
        }
        Ok(frame)
    }
}

impl<E: Env> Env for FrameStack<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.inner.set_render(true);
        let mut step = self.inner.reset(seed)?;
        let frame = self.take_frame(&mut step)?;
        self.stacker.reset(&frame)?;
        self.started = true;
        step.observation.pixels = Some(self.stacker.as_slice().to_vec());
        Ok(step)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        if !self.started {
            return Err(EnvError::NeedsReset("on a frame stack before reset"));
        }
        let mut step = self.inner.step(action)?;
        let frame = self.take_frame(&mut step)?;
        self.stacker.push(&frame)?;
        step.observation.pixels = Some(self.stacker.as_slice().to_vec());
        Ok(step)
    }

    /// The stack always needs the inner frames: rendering stays on.
    fn set_render(&mut self, _on: bool) {}
}
