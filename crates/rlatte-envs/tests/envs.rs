//! Behaviour of the DMC environments: every model loads and steps, seeds are
//! reproducible, initial states are randomised as dm_control does, bad input
//! is an error, episodes truncate at 1000 steps, the physics state can be
//! read and set, and trajectory records replay.
#![cfg(feature = "mujoco")]

mod common;

use std::path::PathBuf;

use rlatte_envs::trajectory::{rollout, ActionSource, TrajectoryHeader, TrajectoryStep};
use rlatte_envs::{DmcConfig, DmcEnv, Env, EnvError, PhysicsState, Task};

fn env(task: Task) -> DmcEnv {
    common::init();
    DmcEnv::new(&DmcConfig::state(task)).unwrap_or_else(|e| panic!("{task}: {e}"))
}

/// Deterministic actions in [-1, 1] without an RNG dependency.
fn action(t: usize, dim: usize) -> Vec<f32> {
    (0..dim)
        .map(|i| (((t * 7 + i * 13) % 17) as f32 / 8.0) - 1.0)
        .collect()
}

fn expected_state_dim(task: Task) -> usize {
    match task {
        Task::CartpoleSwingup => 5,
        Task::WalkerWalk => 24,
        Task::CheetahRun => 17,
        Task::FingerSpin => 9,
        Task::ReacherEasy => 6,
        Task::BallInCupCatch => 8,
        Task::HopperStand => 15,
    }
}

#[test]
fn every_task_loads_and_steps() {
    for task in Task::ALL {
        let mut e = env(task);
        let spec = e.spec().clone();
        assert_eq!(spec.name, task.name());
        assert_eq!(spec.state_dim, expected_state_dim(task), "{task}");
        assert_eq!(spec.max_episode_steps, 1000);
        assert!(spec.pixels.is_none());
        assert!(spec.action_dim() >= 1);
        assert!(spec.action_low.iter().all(|&l| l == -1.0));
        assert!(spec.action_high.iter().all(|&h| h == 1.0));
        let ts = e.reset(1).unwrap();
        assert_eq!(ts.observation.state.len(), spec.state_dim);
        assert!(ts.observation.pixels.is_none());
        let q0 = e.physics_state().qpos;
        for t in 0..5 {
            let ts = e.step(&action(t, spec.action_dim())).unwrap();
            assert_eq!(ts.observation.state.len(), spec.state_dim);
            assert!(ts.observation.state.iter().all(|v| v.is_finite()), "{task}");
            assert!(
                (0.0..=1.0).contains(&ts.reward),
                "{task}: reward {}",
                ts.reward
            );
            assert!(!ts.terminated && !ts.truncated);
        }
        assert_ne!(e.physics_state().qpos, q0, "{task}: the state did not move");
        assert_eq!(e.steps_taken(), 5);
    }
}

#[test]
fn control_timesteps_match_dm_control() {
    let expected = [
        (Task::CartpoleSwingup, 0.01, 1),
        (Task::WalkerWalk, 0.0025, 10),
        (Task::CheetahRun, 0.01, 1),
        (Task::FingerSpin, 0.01, 2),
        (Task::ReacherEasy, 0.02, 1),
        (Task::BallInCupCatch, 0.002, 10),
        (Task::HopperStand, 0.005, 4),
    ];
    for (task, dt, n) in expected {
        let e = env(task);
        assert_eq!(e.physics().timestep(), dt, "{task}");
        assert_eq!(e.n_sub_steps(), n, "{task}");
        assert_eq!(
            e.physics().is_rk4(),
            task == Task::CartpoleSwingup,
            "{task}"
        );
    }
}

#[test]
fn same_seed_same_trajectory_other_seed_other_state() {
    for task in Task::ALL {
        let mut a = env(task);
        let mut b = env(task);
        let ta = a.reset(42).unwrap();
        let tb = b.reset(42).unwrap();
        assert_eq!(ta.observation, tb.observation, "{task}");
        assert_eq!(a.physics_state(), b.physics_state(), "{task}");
        let dim = a.spec().action_dim();
        for t in 0..10 {
            let sa = a.step(&action(t, dim)).unwrap();
            let sb = b.step(&action(t, dim)).unwrap();
            assert_eq!(sa, sb, "{task} step {t}");
        }
        // Resetting the same env again with the same seed repeats the state.
        a.reset(42).unwrap();
        b.reset(43).unwrap();
        let mut c = env(task);
        c.reset(42).unwrap();
        assert_eq!(a.physics_state(), c.physics_state(), "{task}");
        assert_ne!(a.physics_state().qpos, b.physics_state().qpos, "{task}");
    }
}

#[test]
fn initial_states_follow_dm_control_randomisation() {
    use std::f64::consts::PI;
    for seed in 0..20 {
        // cartpole: slider 0.01 N, hinge pi + 0.01 N, qvel 0.01 N.
        let mut e = env(Task::CartpoleSwingup);
        e.reset(seed).unwrap();
        let s = e.physics_state();
        assert!(
            s.qpos[0].abs() < 0.06 && (s.qpos[1] - PI).abs() < 0.06,
            "{s:?}"
        );
        assert!(s.qvel.iter().all(|v| v.abs() < 0.06 && *v != 0.0), "{s:?}");
        // reacher: target radius in [0.05, 0.2], wrist in range, at rest.
        let mut e = env(Task::ReacherEasy);
        e.reset(seed).unwrap();
        let s = e.physics_state();
        let [x, y] = s.model.target_xy.unwrap();
        let r = (x * x + y * y).sqrt();
        assert!((0.05..=0.2).contains(&r), "target radius {r}");
        assert!(s.qpos[0].abs() <= PI && s.qpos[1].abs() <= 160f64.to_radians());
        assert!(s.qvel.iter().all(|&v| v == 0.0));
        // finger and ball in cup: no contact at the start.
        for task in [Task::FingerSpin, Task::BallInCupCatch] {
            let mut e = env(task);
            e.reset(seed).unwrap();
            assert_eq!(e.physics().ncon(), 0, "{task} seed {seed}");
        }
        let mut e = env(Task::BallInCupCatch);
        e.reset(seed).unwrap();
        let q = e.physics_state().qpos;
        assert!(
            (-0.2..0.2).contains(&q[2]) && (0.2..0.5).contains(&q[3]),
            "{q:?}"
        );
        assert_eq!(&q[..2], &[0.0, 0.0]);
        // walker and hopper: root slides untouched, limited joints in range.
        for task in [Task::WalkerWalk, Task::HopperStand] {
            let mut e = env(task);
            e.reset(seed).unwrap();
            let m = e.physics().model();
            let q = e.physics_state().qpos;
            assert_eq!(&q[..2], &[0.0, 0.0], "{task}");
            assert!(q[2].abs() <= PI, "{task}");
            // Joints 3.. are the limited hinges, one qpos each, in order.
            assert_eq!(q.len(), m.ffi().njnt as usize);
            for (j, &qj) in q.iter().enumerate().skip(3) {
                let [lo, hi] = m.jnt_range()[j];
                assert!(
                    m.jnt_limited()[j] && lo <= qj && qj <= hi,
                    "{task} joint {j}"
                );
            }
        }
    }
}

#[test]
fn cheetah_settles_and_restarts_the_clock() {
    let mut e = env(Task::CheetahRun);
    e.reset(3).unwrap();
    assert_eq!(e.physics().data().time(), 0.0);
    let s = e.physics_state();
    // 200 settling steps moved the model and warmed up the solver.
    assert!(s.qvel.iter().any(|&v| v != 0.0));
    assert!(s.qacc_warmstart.unwrap().iter().any(|&v| v != 0.0));
}

#[test]
fn finger_uses_dm_control_hinge_damping_and_reacher_target_size() {
    let e = env(Task::FingerSpin);
    let m = e.physics().model();
    let hinge = m
        .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_JOINT, "hinge")
        .unwrap();
    assert_eq!(m.dof_damping()[m.jnt_dofadr()[hinge] as usize], 0.03);
    let e = env(Task::ReacherEasy);
    let m = e.physics().model();
    let target = m
        .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_GEOM, "target")
        .unwrap();
    assert_eq!(m.geom_size()[target][0], 0.05);
}

#[test]
fn bad_actions_are_errors_and_leave_the_env_usable() {
    let mut e = env(Task::WalkerWalk);
    e.reset(0).unwrap();
    let before = e.physics_state();
    match e.step(&[0.0; 5]) {
        Err(EnvError::ActionLength {
            expected: 6,
            got: 5,
        }) => {}
        other => panic!("{other:?}"),
    }
    assert!(matches!(e.step(&[]), Err(EnvError::ActionLength { .. })));
    let mut a = [0.1f32; 6];
    a[3] = f32::NAN;
    match e.step(&a) {
        Err(EnvError::NonFiniteAction { index: 3, value }) => assert!(value.is_nan()),
        other => panic!("{other:?}"),
    }
    a[3] = f32::INFINITY;
    assert!(matches!(
        e.step(&a),
        Err(EnvError::NonFiniteAction { index: 3, .. })
    ));
    a[3] = f32::NEG_INFINITY;
    assert!(e
        .step(&a)
        .unwrap_err()
        .to_string()
        .contains("not a finite number"));
    assert_eq!(e.physics_state(), before, "a rejected action must not step");
    assert_eq!(e.steps_taken(), 0);
    e.step(&[0.0; 6]).unwrap();
    assert_eq!(e.steps_taken(), 1);
}

#[test]
fn out_of_range_actions_are_clipped() {
    let mut a = env(Task::HopperStand);
    let mut b = env(Task::HopperStand);
    a.reset(5).unwrap();
    b.reset(5).unwrap();
    for _ in 0..5 {
        let ta = a.step(&[7.0, -3.0, 1.5, 0.25]).unwrap();
        let tb = b.step(&[1.0, -1.0, 1.0, 0.25]).unwrap();
        assert_eq!(ta, tb);
    }
    assert_eq!(a.physics().data().ctrl(), &[1.0, -1.0, 1.0, 0.25]);
}

#[test]
fn step_needs_a_reset_first() {
    let mut e = env(Task::ReacherEasy);
    let err = e.step(&[0.0, 0.0]).unwrap_err();
    assert!(matches!(err, EnvError::NeedsReset(_)), "{err}");
    assert!(err.to_string().contains("reset"), "{err}");
}

#[test]
fn episodes_truncate_after_1000_steps() {
    let mut e = env(Task::ReacherEasy);
    e.reset(9).unwrap();
    for t in 1..=1000 {
        let ts = e.step(&action(t, 2)).unwrap();
        assert!(!ts.terminated, "DMC never terminates");
        assert_eq!(ts.truncated, t == 1000, "step {t}");
        assert_eq!(ts.is_last(), t == 1000);
    }
    let err = e.step(&[0.0, 0.0]).unwrap_err();
    assert!(matches!(err, EnvError::NeedsReset(_)), "{err}");
    let ts = e.reset(10).unwrap();
    assert!(!ts.is_last());
    assert_eq!(e.steps_taken(), 0);
    assert!(!e.step(&[0.0, 0.0]).unwrap().truncated);
}

#[test]
fn unknown_task_lists_the_known_ones() {
    let err = "walker_run".parse::<Task>().unwrap_err();
    let msg = err.to_string();
    for t in Task::ALL {
        assert!(msg.contains(t.name()), "{msg}");
    }
    let cfg: Result<DmcConfig, _> = serde_json::from_str(r#"{"task":"walker_run"}"#);
    assert!(cfg.is_err());
    let cfg: DmcConfig = serde_json::from_str(r#"{"task":"walker-walk"}"#).unwrap();
    assert_eq!(cfg.task, Task::WalkerWalk);
    let bad: Result<DmcConfig, _> = serde_json::from_str(r#"{"task":"walker_walk","seed":1}"#);
    assert!(bad.is_err(), "unknown fields are rejected");
}

#[test]
fn missing_models_folder_says_to_run_setup() {
    common::init();
    let cfg = DmcConfig {
        task: Task::CartpoleSwingup,
        models_dir: Some(PathBuf::from("/nonexistent/rlatte/dmc")),
        render: None,
    };
    let err = DmcEnv::new(&cfg).unwrap_err();
    assert!(matches!(err, EnvError::ModelsMissing { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("cargo xtask setup"), "{msg}");
    assert!(msg.contains("/nonexistent/rlatte/dmc"), "{msg}");
    // A folder without the model file.
    let dir = std::env::temp_dir();
    let cfg = DmcConfig {
        task: Task::HopperStand,
        models_dir: Some(dir.join("rlatte-no-models-here")),
        render: None,
    };
    std::fs::create_dir_all(dir.join("rlatte-no-models-here")).unwrap();
    let msg = DmcEnv::new(&cfg).unwrap_err().to_string();
    assert!(
        msg.contains("hopper.xml") && msg.contains("cargo xtask setup"),
        "{msg}"
    );
}

#[test]
fn physics_state_round_trips_and_replays() {
    for task in Task::ALL {
        let mut e = env(task);
        let dim = e.spec().action_dim();
        e.reset(11).unwrap();
        for t in 0..7 {
            e.step(&action(t, dim)).unwrap();
        }
        let saved = e.physics_state();
        let json = serde_json::to_string(&saved).unwrap();
        let restored: PhysicsState = serde_json::from_str(&json).unwrap();
        assert_eq!(restored, saved);
        let first: Vec<_> = (0..5)
            .map(|t| e.step(&action(t + 50, dim)).unwrap())
            .collect();
        // Somewhere else entirely, then back.
        let mut f = env(task);
        f.reset(999).unwrap();
        f.set_physics_state(&restored).unwrap();
        assert_eq!(f.physics_state(), saved, "{task}");
        let second: Vec<_> = (0..5)
            .map(|t| f.step(&action(t + 50, dim)).unwrap())
            .collect();
        assert_eq!(first, second, "{task}");
    }
}

#[test]
fn bad_physics_states_are_errors() {
    let mut e = env(Task::ReacherEasy);
    e.reset(0).unwrap();
    let good = e.physics_state();
    let mut s = good.clone();
    s.qpos.push(0.0);
    assert!(matches!(
        e.set_physics_state(&s),
        Err(EnvError::InvalidState(_))
    ));
    let mut s = good.clone();
    s.qvel[1] = f64::NAN;
    assert!(matches!(
        e.set_physics_state(&s),
        Err(EnvError::InvalidState(_))
    ));
    let mut s = good.clone();
    s.model.target_xy = None;
    assert!(e
        .set_physics_state(&s)
        .unwrap_err()
        .to_string()
        .contains("target_xy"));
    assert_eq!(e.physics_state(), good, "a rejected state changes nothing");
    // A task that randomises no model value rejects one.
    let mut c = env(Task::CartpoleSwingup);
    c.reset(0).unwrap();
    let mut s = c.physics_state();
    s.model.target_xy = Some([0.1, 0.1]);
    assert!(matches!(
        c.set_physics_state(&s),
        Err(EnvError::InvalidState(_))
    ));
}

#[test]
fn rollout_writes_jsonl_that_replays() {
    let mut e = env(Task::FingerSpin);
    let mut buf = Vec::new();
    let sum = rollout(&mut e, 3, 30, &ActionSource::Uniform, &mut buf, None).unwrap();
    assert_eq!(sum.steps, 30);
    assert!(!sum.truncated);
    let text = String::from_utf8(buf).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 31);
    let head: TrajectoryHeader = serde_json::from_str(lines[0]).unwrap();
    assert_eq!((head.task, head.seed), (Task::FingerSpin, 3));
    let steps: Vec<TrajectoryStep> = lines[1..]
        .iter()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(steps.iter().enumerate().all(|(i, s)| s.t == i));
    assert!(steps
        .iter()
        .all(|s| s.action.iter().all(|a| (-1.0..=1.0).contains(a))));
    assert_ne!(steps[0].action, steps[1].action);
    // The same seed gives the same file; the recorded actions replay it.
    let mut again = Vec::new();
    rollout(&mut e, 3, 30, &ActionSource::Uniform, &mut again, None).unwrap();
    assert_eq!(again, text.as_bytes());
    let list = ActionSource::List(steps.iter().map(|s| s.action.clone()).collect());
    let mut replay = Vec::new();
    rollout(&mut e, 3, 30, &list, &mut replay, None).unwrap();
    assert_eq!(replay, text.as_bytes());
    // The header is the state after reset.
    e.reset(3).unwrap();
    assert_eq!(e.physics_state().qpos, head.qpos);
    // Too few actions, or a wrong size, fail before writing.
    let mut none = Vec::new();
    let short = ActionSource::List(vec![vec![0.0, 0.0]; 3]);
    assert!(rollout(&mut e, 3, 30, &short, &mut none, None).is_err());
    let wrong = ActionSource::List(vec![vec![0.0]; 30]);
    assert!(rollout(&mut e, 3, 30, &wrong, &mut none, None).is_err());
    assert!(none.is_empty());
}

#[test]
fn rollout_stops_at_truncation_and_records_model_values() {
    let mut e = env(Task::ReacherEasy);
    let mut buf = Vec::new();
    let sum = rollout(&mut e, 8, 1005, &ActionSource::Uniform, &mut buf, None).unwrap();
    assert_eq!(sum.steps, 1000);
    assert!(sum.truncated);
    let text = String::from_utf8(buf).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1001);
    assert!(
        lines[0].contains("\"model\":{\"target_xy\":["),
        "{}",
        lines[0]
    );
    let last: TrajectoryStep = serde_json::from_str(lines[1000]).unwrap();
    assert!(last.truncated && last.t == 999);
    let before: TrajectoryStep = serde_json::from_str(lines[999]).unwrap();
    assert!(!before.truncated);
}

#[test]
fn pixels_come_once_per_control_step_and_can_be_turned_off() {
    common::init();
    let cfg = DmcConfig {
        task: Task::ReacherEasy,
        models_dir: None,
        render: Some(rlatte_envs::render::RenderConfig {
            width: 64,
            height: 48,
            ..Default::default()
        }),
    };
    let mut e = DmcEnv::new(&cfg).unwrap();
    let shape = e.spec().pixels.expect("the spec gives the pixel shape");
    assert_eq!((shape.channels, shape.height, shape.width), (3, 48, 64));
    let first = e
        .reset(4)
        .unwrap()
        .observation
        .pixels
        .expect("pixels at reset");
    assert_eq!(first.len(), shape.len());
    let mut moved = false;
    for _ in 0..5 {
        let px = e.step(&[1.0, -1.0]).unwrap().observation.pixels.unwrap();
        assert_eq!(px.len(), shape.len());
        moved |= px != first;
    }
    assert!(moved, "the arm moved, the frame must change");
    e.set_render(false);
    assert!(e.step(&[1.0, -1.0]).unwrap().observation.pixels.is_none());
    e.set_render(true);
    assert!(e.step(&[1.0, -1.0]).unwrap().observation.pixels.is_some());
    // The same state renders the same frame.
    let st = e.physics_state();
    let a = e.set_physics_state(&st).unwrap().pixels.unwrap();
    let b = e.set_physics_state(&st).unwrap().pixels.unwrap();
    assert_eq!(a, b);
}

/// Every pose field the shortcut computes, as bits.
fn pose_bits(d: &rlatte_envs::dmc::MjDataOwned) -> Vec<u64> {
    let mut v = Vec::new();
    let mut add = |xs: &[f64]| v.extend(xs.iter().map(|x| x.to_bits()));
    for a in d.xpos() {
        add(a);
    }
    for a in d.xmat() {
        add(a);
    }
    for a in d.xipos() {
        add(a);
    }
    for a in d.geom_xpos() {
        add(a);
    }
    for a in d.geom_xmat() {
        add(a);
    }
    for a in d.site_xpos() {
        add(a);
    }
    for a in d.cam_xpos() {
        add(a);
    }
    for a in d.cam_xmat() {
        add(a);
    }
    for a in d.light_xpos() {
        add(a);
    }
    for a in d.light_xdir() {
        add(a);
    }
    for a in d.subtree_com() {
        add(a);
    }
    v
}

#[test]
fn cartpole_pose_only_finish_equals_a_full_step1() {
    let mut e = env(Task::CartpoleSwingup);
    assert!(e.physics().finishes_with_poses_only());
    for task in Task::ALL
        .into_iter()
        .filter(|t| *t != Task::CartpoleSwingup)
    {
        assert!(!env(task).physics().finishes_with_poses_only(), "{task}");
    }
    e.reset(2).unwrap();
    for t in 0..200 {
        let ts = e.step(&action(t, 1)).unwrap();
        let before = pose_bits(e.physics().data());
        let obs = e.state_observation();
        let reward = e.current_reward();
        assert_eq!(reward, ts.reward);
        // A full mj_step1 from the same state recomputes the same poses.
        e.physics_mut().data_mut().step1();
        assert_eq!(pose_bits(e.physics().data()), before, "step {t}");
        assert_eq!(e.state_observation(), obs);
        assert_eq!(e.current_reward().to_bits(), reward.to_bits());
    }
}

#[test]
fn cartpole_frames_after_a_step_equal_frames_after_a_forward() {
    common::init();
    let cfg = DmcConfig {
        task: Task::CartpoleSwingup,
        models_dir: None,
        render: Some(rlatte_envs::render::RenderConfig {
            width: 64,
            height: 64,
            ..Default::default()
        }),
    };
    let mut e = DmcEnv::new(&cfg).unwrap();
    e.reset(1).unwrap();
    for t in 0..3 {
        let stepped = e.step(&action(t, 1)).unwrap().observation.pixels.unwrap();
        let st = e.physics_state();
        let forwarded = e.set_physics_state(&st).unwrap().pixels.unwrap();
        assert_eq!(stepped, forwarded, "step {t}");
    }
}
