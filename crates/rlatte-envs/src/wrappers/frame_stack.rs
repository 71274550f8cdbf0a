//! [`FrameStack`]: the last k frames, channels-first, oldest first.

use std::collections::VecDeque;

use crate::env::{Env, EnvSpec, PixelShape, TimeStep};
use crate::error::EnvError;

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
    frames: VecDeque<Vec<u8>>,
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
            frames: VecDeque::with_capacity(k),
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

    /// The stack as one channels-first buffer, oldest frame first.
    fn stacked(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.k * self.frame.len());
        for f in &self.frames {
            out.extend_from_slice(f);
        }
        out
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
        self.frames.clear();
        for _ in 1..self.k {
            self.frames.push_back(frame.clone());
        }
        self.frames.push_back(frame);
        step.observation.pixels = Some(self.stacked());
        Ok(step)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        if self.frames.len() != self.k {
            return Err(EnvError::NeedsReset("on a frame stack before reset"));
        }
        let mut step = self.inner.step(action)?;
        let frame = self.take_frame(&mut step)?;
        let _ = self.frames.pop_front();
        self.frames.push_back(frame);
        step.observation.pixels = Some(self.stacked());
        Ok(step)
    }

    /// The stack always needs the inner frames: rendering stays on.
    fn set_render(&mut self, _on: bool) {}
}
