//! [`Resize`]: area-resize every pixel observation to a square size (the
//! paper's 100×100 renders brought to 84×84).

use crate::env::{Env, EnvSpec, PixelShape, TimeStep};
use crate::error::EnvError;

/// Area-resizes every pixel observation to `size`×`size` (box filter over
/// the source pixels each target pixel covers, as [`super::image_ops::area_resize`]).
pub struct Resize<E> {
    inner: E,
    spec: EnvSpec,
    from: PixelShape,
}

impl<E: Env> Resize<E> {
    /// Wrap `inner`, whose spec must have pixels.
    pub fn new(inner: E, size: usize) -> Result<Self, EnvError> {
        let from = inner.spec().pixels.ok_or_else(|| {
            EnvError::InvalidArgument("Resize needs an environment that renders".into())
        })?;
        let mut spec = inner.spec().clone();
        spec.pixels = Some(PixelShape {
            channels: from.channels,
            height: size,
            width: size,
        });
        Ok(Self { inner, spec, from })
    }

    fn map(&self, mut ts: TimeStep) -> Result<TimeStep, EnvError> {
        if let Some(px) = ts.observation.pixels.take() {
            let Some(to) = self.spec.pixels else {
                return Err(EnvError::InvalidArgument(
                    "Resize lost its pixel spec".into(),
                ));
            };
            ts.observation.pixels = Some(super::image_ops::area_resize(
                &px,
                self.from.channels,
                self.from.height,
                self.from.width,
                to.height,
                to.width,
            )?);
        }
        Ok(ts)
    }
}

impl<E: Env> Env for Resize<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let ts = self.inner.reset(seed)?;
        self.map(ts)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let ts = self.inner.step(action)?;
        self.map(ts)
    }
    fn set_render(&mut self, on: bool) {
        self.inner.set_render(on)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Observation;

    fn spec(pixels: Option<PixelShape>) -> EnvSpec {
        EnvSpec {
            name: "ramp".into(),
            action_low: vec![-1.0],
            action_high: vec![1.0],
            state_dim: 1,
            pixels,
            max_episode_steps: 10,
            control_timestep: 0.01,
        }
    }

    /// A rendering env whose frames are a fixed ramp.
    struct Ramp {
        spec: EnvSpec,
    }

    impl Env for Ramp {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, _seed: u64) -> Result<TimeStep, EnvError> {
            self.step(&[0.0])
        }
        fn step(&mut self, _action: &[f32]) -> Result<TimeStep, EnvError> {
            let px: Vec<u8> = (0..3 * 4 * 4).map(|i| (i % 16) as u8 * 10).collect();
            Ok(TimeStep {
                reward: 0.0,
                observation: Observation {
                    state: vec![0.0],
                    pixels: Some(px),
                },
                terminated: false,
                truncated: false,
            })
        }
        fn set_render(&mut self, _on: bool) {}
    }

    #[test]
    fn frames_and_spec_take_the_new_size() {
        let shape = PixelShape {
            channels: 3,
            height: 4,
            width: 4,
        };
        let mut env = Resize::new(
            Ramp {
                spec: spec(Some(shape)),
            },
            2,
        )
        .unwrap();
        let p = env.spec().pixels.unwrap();
        assert_eq!((p.channels, p.height, p.width), (3, 2, 2));
        let px = env.reset(0).unwrap().observation.pixels.unwrap();
        assert_eq!(px.len(), 3 * 2 * 2);
        // each output pixel is the mean of a 2×2 block of the ramp 0, 10, ..., 150
        assert_eq!(&px[..4], &[25, 45, 105, 125]);
        let no_pixels = Ramp { spec: spec(None) };
        assert!(Resize::new(no_pixels, 2).is_err());
    }
}
