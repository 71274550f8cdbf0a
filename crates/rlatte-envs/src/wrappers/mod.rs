//! Environment wrappers (no MuJoCo): [`ActionRepeat`], [`FrameStack`], [`Resize`], and the image operations
//! the agent side applies to channels-first u8 frames ([`image_ops`]).
//!
//! Each wrapper is a plain struct over any `E: Env`, itself an [`Env`], so they nest:
//! `FrameStack::new(ActionRepeat::new(env, 8)?, 3)?`. `Box<dyn Env>` is an [`Env`] too.

mod action_repeat;
mod frame_stack;
pub mod image_ops;
mod resize;

pub use action_repeat::ActionRepeat;
pub use frame_stack::FrameStack;
pub use resize::Resize;

use crate::env::{Env, EnvSpec, TimeStep};
use crate::error::EnvError;

/// A boxed environment is an environment, so wrappers and agents can hold `Box<dyn Env>`.
impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        (**self).reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        (**self).step(action)
    }

    fn set_render(&mut self, on: bool) {
        (**self).set_render(on)
    }
}
