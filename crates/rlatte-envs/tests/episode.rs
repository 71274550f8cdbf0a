//! The episode runner ([`rlatte_envs::Episode`], [`rlatte_envs::run_episode`])
//! on fake environments: observations, stacking, resizing, action mapping,
//! returns, the over-long-episode error, and stepping past the end.

mod wrappers_common;

use rlatte_envs::{
    run_episode, Env, EnvError, EnvSpec, Episode, Observation, Observe, PolicyObs, TimeStep,
};
use wrappers_common::{FakeEnv, SHAPE};

#[test]
fn state_episode_sums_rewards_and_maps_actions_to_bounds() {
    let mut env = FakeEnv::new(4);
    env.spec.action_low = vec![0.0];
    env.spec.action_high = vec![10.0];
    let mut seen = Vec::new();
    let s = run_episode::<EnvError>(&mut env, 7, Observe::State, |obs| {
        match obs {
            PolicyObs::State(x) => seen.push(x[0]),
            PolicyObs::Pixels(_) => panic!("state policy shown pixels"),
        }
        Ok(vec![0.5])
    })
    .unwrap();
    assert_eq!(s.steps, 4);
    assert_eq!(s.episode_return, 1.0 + 2.0 + 3.0 + 4.0);
    assert_eq!(seen, vec![0.0, 1.0, 2.0, 3.0]);
    // 0.5 in [-1, 1] is 7.5 in [0, 10]
    assert!(env.actions.iter().all(|a| a == &[7.5]), "{:?}", env.actions);
}

#[test]
fn pixel_episode_stacks_frames_oldest_first() {
    let mut env = FakeEnv::new(3);
    let mut stacks = Vec::new();
    let obs = Observe::Pixels {
        frames: 2,
        resize: None,
    };
    run_episode::<EnvError>(&mut env, 0, obs, |o| {
        let PolicyObs::Pixels(p) = o else {
            panic!("pixel policy shown state")
        };
        assert_eq!(p.len(), 2 * SHAPE.len());
        stacks.push((p[0], p[SHAPE.len()]));
        Ok(vec![0.0])
    })
    .unwrap();
    // frame t is filled with byte t; the first frame repeats after reset
    assert_eq!(stacks, vec![(0, 0), (0, 1), (1, 2)]);
}

#[test]
fn resized_frames_have_the_asked_size() {
    let mut env = FakeEnv::new(2);
    let obs = Observe::Pixels {
        frames: 3,
        resize: Some((1, 1)),
    };
    let mut ep = Episode::start(&mut env, 0, obs).unwrap();
    assert_eq!(ep.stacked().unwrap().len(), 3 * 3);
    ep.step(&mut env, &[0.0]).unwrap();
    // the newest (area-averaged) frame is all 1s
    assert_eq!(&ep.stacked().unwrap()[6..], &[1, 1, 1]);
    let bad = Observe::Pixels {
        frames: 1,
        resize: Some((0, 4)),
    };
    assert!(Episode::start(&mut env, 0, bad).is_err());
}

#[test]
fn stepping_after_the_end_is_an_error() {
    let mut env = FakeEnv::new(1);
    let mut ep = Episode::start(&mut env, 0, Observe::State).unwrap();
    assert!(!ep.is_over());
    assert!(ep.step(&mut env, &[0.0]).unwrap().truncated);
    assert!(ep.is_over());
    assert!(matches!(
        ep.step(&mut env, &[0.0]),
        Err(EnvError::NeedsReset(_))
    ));
    assert_eq!(env.steps, 1);
}

#[test]
fn pixels_without_rendering_are_an_error() {
    let mut env = FakeEnv::new(3);
    env.spec.pixels = None;
    let obs = Observe::Pixels {
        frames: 1,
        resize: None,
    };
    let err = Episode::start(&mut env, 0, obs).unwrap_err().to_string();
    assert!(err.contains("renders none"), "{err}");
}

/// Never ends an episode, though its spec says 3 steps.
struct NeverEnds(EnvSpec);

impl Env for NeverEnds {
    fn spec(&self) -> &EnvSpec {
        &self.0
    }
    fn reset(&mut self, _seed: u64) -> Result<TimeStep, EnvError> {
        self.step(&[0.0])
    }
    fn step(&mut self, _action: &[f32]) -> Result<TimeStep, EnvError> {
        Ok(TimeStep {
            observation: Observation {
                state: vec![0.0],
                pixels: None,
            },
            reward: 1.0,
            terminated: false,
            truncated: false,
        })
    }
    fn set_render(&mut self, _on: bool) {}
}

#[test]
fn an_episode_past_its_limit_is_an_error_naming_the_env() {
    let mut spec = FakeEnv::new(3).spec;
    spec.name = "endless".into();
    spec.pixels = None;
    let mut env = NeverEnds(spec);
    let mut calls = 0;
    let err = run_episode::<EnvError>(&mut env, 0, Observe::State, |_| {
        calls += 1;
        Ok(vec![0.0])
    })
    .unwrap_err();
    assert!(
        matches!(
            err,
            EnvError::EpisodeTooLong {
                steps: 4,
                max: 3,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("`endless`"), "{err}");
    assert_eq!(calls, 4);
}
