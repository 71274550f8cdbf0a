//! ActionRepeat over a fake environment: reward sums, early stop at the episode's end, one
//! render per agent step, spec changes, bad input.

mod wrappers_common;

use rlatte_envs::wrappers::ActionRepeat;
use rlatte_envs::Env;
use wrappers_common::FakeEnv;

#[test]
fn sums_rewards_and_renders_once_per_agent_step() {
    let mut env = ActionRepeat::new(FakeEnv::new(1000), 4).unwrap();
    let first = env.reset(0).unwrap();
    assert_eq!(first.observation.pixels.as_deref(), Some(&[0u8; 12][..]));
    let renders_after_reset = env.inner().renders;
    let s = env.step(&[0.5]).unwrap();
    assert_eq!(env.inner().steps, 4);
    assert_eq!(s.reward, (1 + 2 + 3 + 4) as f64);
    assert_eq!(
        env.inner().renders - renders_after_reset,
        1,
        "render only on the last sub-step"
    );
    assert_eq!(s.observation.pixels.as_deref(), Some(&[4u8; 12][..]));
    assert_eq!(s.observation.state, vec![4.0]);
    assert!(env.inner().actions.iter().all(|a| a == &[0.5]));
    let s = env.step(&[0.0]).unwrap();
    assert_eq!(s.reward, (5 + 6 + 7 + 8) as f64);
    assert_eq!(env.inner().renders - renders_after_reset, 2);
}

#[test]
fn stops_at_truncation_and_still_renders_the_last_frame() {
    // Limit 10 with repeat 4: agent steps cover 1-4, 5-8, 9-10.
    let mut env = ActionRepeat::new(FakeEnv::new(10), 4).unwrap();
    assert_eq!(env.spec().max_episode_steps, 3);
    assert!((env.spec().control_timestep - 0.04).abs() < 1e-12);
    env.reset(1).unwrap();
    env.step(&[0.0]).unwrap();
    let s = env.step(&[0.0]).unwrap();
    assert!(!s.is_last());
    let s = env.step(&[0.0]).unwrap();
    assert!(s.truncated && !s.terminated);
    assert_eq!(s.reward, 19.0);
    assert_eq!(env.inner().steps, 10, "no sub-step past the episode's end");
    assert_eq!(s.observation.pixels.as_deref(), Some(&[10u8; 12][..]));
}

#[test]
fn termination_before_the_frame_is_an_error_not_a_wrong_frame() {
    let mut fake = FakeEnv::new(1000);
    fake.terminate_at = Some(2);
    let mut env = ActionRepeat::new(fake, 4).unwrap();
    env.reset(0).unwrap();
    let e = env.step(&[0.0]).unwrap_err().to_string();
    assert!(e.contains("terminated on sub-step 2 of 4"), "{e}");
    // With rendering off the same termination is an ordinary last step.
    let mut fake = FakeEnv::new(1000);
    fake.terminate_at = Some(2);
    let mut env = ActionRepeat::new(fake, 4).unwrap();
    env.set_render(false);
    env.reset(0).unwrap();
    let s = env.step(&[0.0]).unwrap();
    assert!(s.terminated && s.observation.pixels.is_none());
    assert_eq!(s.reward, 3.0);
    assert_eq!(env.inner().renders, 0);
}

#[test]
fn repeat_one_is_the_inner_env_and_zero_is_refused() {
    let mut env = ActionRepeat::new(FakeEnv::new(5), 1).unwrap();
    env.reset(0).unwrap();
    let s = env.step(&[0.1]).unwrap();
    assert_eq!(
        (s.reward, env.inner().steps, env.inner().renders),
        (1.0, 1, 2)
    );
    assert!(ActionRepeat::new(FakeEnv::new(5), 0).is_err());
}

#[test]
fn boxed_env_works_too() {
    let inner: Box<dyn Env> = Box::new(FakeEnv::new(100));
    let mut env = ActionRepeat::new(inner, 2).unwrap();
    env.reset(0).unwrap();
    assert_eq!(env.step(&[0.0]).unwrap().reward, 3.0);
}
