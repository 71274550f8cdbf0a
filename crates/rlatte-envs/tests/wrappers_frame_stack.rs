//! FrameStack over a fake environment: oldest frame first, refilled at reset, spec, nesting.

mod wrappers_common;

use rlatte_envs::wrappers::{ActionRepeat, FrameStack};
use rlatte_envs::Env;
use wrappers_common::{FakeEnv, SHAPE};

/// The frame indices held by a stacked observation (each frame is filled with its index).
fn frame_ids(pixels: &[u8]) -> Vec<u8> {
    pixels
        .chunks(SHAPE.len())
        .map(|f| {
            assert!(f.iter().all(|&b| b == f[0]), "a frame got mixed");
            f[0]
        })
        .collect()
}

#[test]
fn stacks_oldest_first_and_refills_at_reset() {
    let mut env = FrameStack::new(FakeEnv::new(100), 3).unwrap();
    let shape = env.spec().pixels.unwrap();
    assert_eq!((shape.channels, shape.height, shape.width), (9, 2, 2));
    let s = env.reset(0).unwrap();
    assert_eq!(
        frame_ids(s.observation.pixels.as_ref().unwrap()),
        vec![0, 0, 0]
    );
    let s = env.step(&[0.0]).unwrap();
    assert_eq!(s.observation.pixels.as_ref().unwrap().len(), shape.len());
    assert_eq!(
        frame_ids(s.observation.pixels.as_ref().unwrap()),
        vec![0, 0, 1]
    );
    env.step(&[0.0]).unwrap();
    let s = env.step(&[0.0]).unwrap();
    assert_eq!(
        frame_ids(s.observation.pixels.as_ref().unwrap()),
        vec![1, 2, 3]
    );
    assert_eq!(s.observation.state, vec![3.0]);
    assert_eq!(s.reward, 3.0);
    let s = env.reset(5).unwrap();
    assert_eq!(
        frame_ids(s.observation.pixels.as_ref().unwrap()),
        vec![0, 0, 0]
    );
}

#[test]
fn step_before_reset_and_no_pixels_are_errors() {
    let mut env = FrameStack::new(FakeEnv::new(100), 2).unwrap();
    assert!(env.step(&[0.0]).is_err());
    let mut blind = FakeEnv::new(100);
    blind.spec.pixels = None;
    assert!(FrameStack::new(blind, 3).is_err());
    assert!(FrameStack::new(FakeEnv::new(100), 0).is_err());
}

#[test]
fn nests_over_action_repeat() {
    let mut env = FrameStack::new(ActionRepeat::new(FakeEnv::new(100), 2).unwrap(), 3).unwrap();
    env.reset(0).unwrap();
    env.step(&[0.0]).unwrap();
    let s = env.step(&[0.0]).unwrap();
    assert_eq!(
        frame_ids(s.observation.pixels.as_ref().unwrap()),
        vec![0, 2, 4]
    );
    assert_eq!(s.reward, 3.0 + 4.0);
    // One render at reset and one per agent step.
    assert_eq!(env.inner().inner().renders, 3);
}
