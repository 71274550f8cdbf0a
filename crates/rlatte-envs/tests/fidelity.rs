//! Fidelity against dm_control 1.0.50: replays the reference trajectories
//! that `scripts/dmc_reference.py` recorded (tests/fixtures/<task>.json) and
//! checks rewards, qpos, qvel and the state observation within 1e-6 at every
//! control step, for every task; and replays dm_control's reset itself with
//! the random numbers numpy drew, checking the initial state.
#![cfg(feature = "mujoco")]

use std::path::PathBuf;

mod common;

use rlatte_envs::dmc::Draw;
use rlatte_envs::{DmcConfig, DmcEnv, Env, EnvError, ModelValues, PhysicsState, Task};

const TOL: f64 = 1e-6;

#[derive(serde::Deserialize)]
struct Initial {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    qacc_warmstart: Vec<f64>,
    model: ModelValues,
    observation: Vec<f64>,
    draws: Vec<Draw>,
}

#[derive(serde::Deserialize)]
struct Step {
    action: Vec<f32>,
    reward: f64,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    observation: Vec<f64>,
}

#[derive(serde::Deserialize)]
struct Fixture {
    task: Task,
    timestep: f64,
    n_sub_steps: usize,
    initial: Initial,
    steps: Vec<Step>,
}

fn load(task: Task) -> Fixture {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(format!("{}.json", task.name()));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path:?}: {e}"))
}

/// Largest |a - b|, after checking the lengths agree.
fn max_diff(what: &str, t: usize, a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "{what} length at step {t}");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn replay(task: Task) {
    common::init();
    let fx = load(task);
    assert_eq!(fx.task, task);
    let mut env = DmcEnv::new(&DmcConfig::state(task)).expect("model loads");
    assert_eq!(env.n_sub_steps(), fx.n_sub_steps, "n_sub_steps");
    assert_eq!(env.physics().timestep(), fx.timestep, "timestep");
    let spec = env.spec().clone();
    assert_eq!(
        spec.control_timestep,
        fx.timestep * fx.n_sub_steps as f64,
        "control timestep"
    );
    assert_eq!(spec.state_dim, fx.initial.observation.len(), "state dim");

    env.reset(12345).unwrap();
    let obs = env
        .set_physics_state(&PhysicsState {
            qpos: fx.initial.qpos.clone(),
            qvel: fx.initial.qvel.clone(),
            qacc_warmstart: Some(fx.initial.qacc_warmstart.clone()),
            model: fx.initial.model.clone(),
        })
        .unwrap();
    let d0 = max_diff(
        "observation",
        0,
        &env.state_observation(),
        &fx.initial.observation,
    );
    assert!(d0 <= TOL, "{task}: initial observation differs by {d0}");
    assert_eq!(obs.state.len(), spec.state_dim);
    assert_eq!(env.physics_state().model, fx.initial.model);

    let mut worst = [0f64; 4];
    let mut rewards_one = 0;
    for (t, s) in fx.steps.iter().enumerate() {
        let ts = env.step(&s.action).unwrap();
        let st = env.physics_state();
        let obs64 = env.state_observation();
        let diffs = [
            (ts.reward - s.reward).abs(),
            max_diff("qpos", t, &st.qpos, &s.qpos),
            max_diff("qvel", t, &st.qvel, &s.qvel),
            max_diff("observation", t, &obs64, &s.observation),
        ];
        for (k, name) in ["reward", "qpos", "qvel", "observation"].iter().enumerate() {
            assert!(
                diffs[k] <= TOL,
                "{task}: {name} differs by {} at step {t} (reward rust {} dm_control {})",
                diffs[k],
                ts.reward,
                s.reward
            );
            worst[k] = worst[k].max(diffs[k]);
        }
        // The f32 observation is the f64 one, rounded.
        for (a, b) in ts.observation.state.iter().zip(&obs64) {
            assert_eq!(*a, *b as f32);
        }
        assert!(!ts.terminated && !ts.truncated);
        if s.reward == 1.0 {
            rewards_one += 1;
        }
    }
    assert!(fx.steps.len() >= 100, "fixture too short");
    if matches!(
        task,
        Task::FingerSpin | Task::ReacherEasy | Task::BallInCupCatch
    ) {
        assert!(
            rewards_one > 0 && rewards_one < fx.steps.len(),
            "{task}: the sparse reward must change in the fixture"
        );
    }
    println!(
        "{task}: {} steps, max |diff| reward {:.1e} qpos {:.1e} qvel {:.1e} obs {:.1e}",
        fx.steps.len(),
        worst[0],
        worst[1],
        worst[2],
        worst[3]
    );
}

/// Reset with dm_control's recorded draws: the same initial state.
fn replay_reset(task: Task) {
    common::init();
    let fx = load(task);
    let mut env = DmcEnv::new(&DmcConfig::state(task)).unwrap();
    assert!(!fx.initial.draws.is_empty());
    env.reset_with_draws(fx.initial.draws.clone())
        .unwrap_or_else(|e| panic!("{task}: {e}"));
    let st = env.physics_state();
    let d = [
        max_diff("qpos", 0, &st.qpos, &fx.initial.qpos),
        max_diff("qvel", 0, &st.qvel, &fx.initial.qvel),
        max_diff(
            "observation",
            0,
            &env.state_observation(),
            &fx.initial.observation,
        ),
    ];
    assert!(d.iter().all(|&x| x <= TOL), "{task}: reset differs {d:?}");
    // The warm start only matters for cheetah (200 settling steps); compare loosely.
    let w = max_diff(
        "qacc_warmstart",
        0,
        &st.qacc_warmstart.unwrap(),
        &fx.initial.qacc_warmstart,
    );
    assert!(w <= 1e-4, "{task}: warm start differs by {w}");
    match (st.model.target_xy, fx.initial.model.target_xy) {
        (Some(a), Some(b)) => assert!((a[0] - b[0]).abs() <= TOL && (a[1] - b[1]).abs() <= TOL),
        (None, None) => {}
        other => panic!("{task}: model values {other:?}"),
    }
    println!(
        "{task}: reset from {} recorded draws, max |diff| {:.1e}",
        fx.initial.draws.len(),
        d.iter().fold(0.0f64, |a, &b| a.max(b))
    );
}

#[test]
fn resets_match_dm_control_with_its_draws() {
    for task in Task::ALL {
        replay_reset(task);
    }
}

#[test]
fn a_replay_that_does_not_fit_the_task_is_an_error() {
    common::init();
    let fx = load(Task::ReacherEasy);
    let mut env = DmcEnv::new(&DmcConfig::state(Task::ReacherEasy)).unwrap();
    let mut short = fx.initial.draws.clone();
    short.pop();
    assert!(matches!(
        env.reset_with_draws(short),
        Err(EnvError::InvalidArgument(_))
    ));
    let mut long = fx.initial.draws.clone();
    long.push(Draw::Normal(0.0));
    assert!(env.reset_with_draws(long).is_err());
    let mut wrong = fx.initial.draws.clone();
    wrong[0] = Draw::Normal(0.5);
    let msg = env.reset_with_draws(wrong).unwrap_err().to_string();
    assert!(msg.contains("uniform"), "{msg}");
    let mut bounds = fx.initial.draws.clone();
    bounds[0] = Draw::Uniform([-1.0, 1.0, 0.5]);
    assert!(env.reset_with_draws(bounds).is_err());
    // A failed reset leaves the env needing a reset.
    assert!(env.step(&[0.0, 0.0]).is_err());
    env.reset_with_draws(fx.initial.draws.clone()).unwrap();
    env.step(&[0.0, 0.0]).unwrap();
}

#[test]
fn cartpole_swingup_matches_dm_control() {
    replay(Task::CartpoleSwingup);
}

#[test]
fn walker_walk_matches_dm_control() {
    replay(Task::WalkerWalk);
}

#[test]
fn cheetah_run_matches_dm_control() {
    replay(Task::CheetahRun);
}

#[test]
fn finger_spin_matches_dm_control() {
    replay(Task::FingerSpin);
}

#[test]
fn reacher_easy_matches_dm_control() {
    replay(Task::ReacherEasy);
}

#[test]
fn ball_in_cup_catch_matches_dm_control() {
    replay(Task::BallInCupCatch);
}

#[test]
fn hopper_stand_matches_dm_control() {
    replay(Task::HopperStand);
}

#[test]
fn out_of_range_actions_are_in_the_fixtures() {
    // cartpole and hopper replay actions beyond [-1, 1]: dm_control hands them
    // to MuJoCo as given, rlatte clips them; the replay above shows both agree.
    for task in [Task::CartpoleSwingup, Task::HopperStand] {
        let fx = load(task);
        let outside = fx
            .steps
            .iter()
            .flat_map(|s| s.action.iter())
            .filter(|a| a.abs() > 1.0)
            .count();
        assert!(outside > 0, "{task}: no out-of-range action");
    }
}
