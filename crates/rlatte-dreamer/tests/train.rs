//! Dreamer's loop on a small pixel env: schedule, checkpoints, an exact
//! resume, the evaluation episode, and the replay's handling of short
//! episodes and bad files.

mod common;

use std::path::PathBuf;

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_dreamer::{
    read_dreamer_checkpoint, write_dreamer_checkpoint, DreamerCheckpoint, DreamerCheckpointKind,
    DreamerCheckpointSink, DreamerError, DreamerObserver, DreamerTrainer, EpisodeReplay,
    NoopDreamerObserver, TrainStepMetrics,
};
use rlatte_sac::{EvalMetrics, StepCounter};

/// Keeps every checkpoint as a folder named after its env step.
struct DirSink(PathBuf, Vec<(u64, DreamerCheckpointKind)>);

impl DreamerCheckpointSink for DirSink {
    fn save(
        &mut self,
        ckpt: &DreamerCheckpoint<'_>,
        kind: DreamerCheckpointKind,
    ) -> rlatte_dreamer::Result<()> {
        let step = ckpt.state.counter.env_steps();
        self.1.push((step, kind));
        write_dreamer_checkpoint(ckpt, kind, &self.0.join(format!("step-{step}")))
    }
}

#[derive(Default)]
struct Log {
    train: Vec<(u64, u64, f32)>,
    evals: Vec<EvalMetrics>,
    episodes: usize,
}

impl DreamerObserver for Log {
    fn on_episode(&mut self, _: &rlatte_sac::EpisodeMetrics) {
        self.episodes += 1;
    }
    fn on_train_step(&mut self, m: &TrainStepMetrics, at: &StepCounter) {
        self.train
            .push((m.train_step, at.env_steps(), m.model_loss));
    }
    fn on_eval(&mut self, m: &EvalMetrics) {
        self.evals.push(m.clone());
    }
}

fn tensors_equal(a: &DreamerTrainer, b: &DreamerTrainer) {
    let (ta, tb) = (
        a.agent().state_tensors().unwrap(),
        b.agent().state_tensors().unwrap(),
    );
    assert_eq!(ta.len(), tb.len());
    for (k, v) in &ta {
        let d = (v.to_dtype(candle_core::DType::F64).unwrap()
            - tb[k].to_dtype(candle_core::DType::F64).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
        assert_eq!(d, 0.0, "{k} differs");
    }
}

#[test]
fn the_schedule_follows_dreamer_and_a_resumed_run_continues_bit_for_bit() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let (cfg, train) = (common::tiny_config(), common::tiny_train());
    let mut env = common::PointEnv::new(10);
    let mut eval_env = common::PointEnv::new(10);
    let spec = rlatte_envs::Env::spec(&env).clone();

    let mut full = DreamerTrainer::new(&cfg, &train, &spec, &dev).unwrap();
    let mut log = Log::default();
    let mut sink = DirSink(dir.path().join("full"), vec![]);
    let s = full
        .run(&mut env, &mut eval_env, &mut log, &mut sink)
        .unwrap();
    assert_eq!((s.env_steps, s.interrupted), (120, false));
    assert_eq!(log.episodes, 12);
    // Prefill 20 env steps, then 2 training steps every 10 env steps:
    // at 20, 30, ..., 110 (10 rounds), each before acting at that step.
    let rounds: Vec<u64> = log.train.iter().map(|t| t.1).step_by(2).collect();
    assert_eq!(rounds, (2..12).map(|i| i * 10).collect::<Vec<_>>());
    assert_eq!(log.train.len(), 20);
    assert!(log.train.iter().enumerate().all(|(i, t)| t.0 == i as u64));
    // Evaluations at 0, 40, 80, 120.
    let at: Vec<u64> = log.evals.iter().map(|e| e.env_steps).collect();
    assert_eq!(at, vec![0, 40, 80, 120]);
    assert_eq!(
        sink.1,
        vec![
            (40, DreamerCheckpointKind::Periodic),
            (80, DreamerCheckpointKind::Periodic),
            (120, DreamerCheckpointKind::Final)
        ]
    );

    // Resume from the checkpoint at 40 env steps and run to the end.
    let ck = read_dreamer_checkpoint(&dir.path().join("full/step-40"), &dev, true).unwrap();
    assert_eq!(ck.replay.as_ref().unwrap().episodes().len(), 4);
    let mut resumed = DreamerTrainer::resume(ck, &dev).unwrap();
    let mut log2 = Log::default();
    let mut sink2 = DirSink(dir.path().join("resumed"), vec![]);
    let mut env = common::PointEnv::new(10);
    resumed
        .run(&mut env, &mut eval_env, &mut log2, &mut sink2)
        .unwrap();
    tensors_equal(&full, &resumed);
    assert_eq!(full.replay(), resumed.replay());
    // The resumed part logs exactly what the full run logged after 40.
    let tail: Vec<_> = log.train.iter().filter(|t| t.1 >= 40).cloned().collect();
    assert_eq!(log2.train, tail);
    assert_eq!(
        log2.evals.iter().map(|e| e.mean_return).collect::<Vec<_>>(),
        log.evals[1..]
            .iter()
            .map(|e| e.mean_return)
            .collect::<Vec<_>>()
    );
}

/// A prefill shorter than one episode: the first round waits for the first
/// stored episode (10 steps, at env step 10) instead of failing with
/// `NotEnoughData`, and the schedule counts from there.
#[test]
fn a_prefill_shorter_than_an_episode_delays_the_first_round() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let train = rlatte_dreamer::DreamerTrainConfig {
        env_steps: 40,
        prefill_env_steps: 3,
        train_every_env_steps: 15,
        ..common::tiny_train()
    };
    let mut env = common::PointEnv::new(10);
    let mut eval_env = common::PointEnv::new(10);
    let spec = rlatte_envs::Env::spec(&env).clone();
    let mut t = DreamerTrainer::new(&common::tiny_config(), &train, &spec, &dev).unwrap();
    let mut log = Log::default();
    let mut sink = DirSink(dir.path().to_path_buf(), vec![]);
    let s = t.run(&mut env, &mut eval_env, &mut log, &mut sink).unwrap();
    assert_eq!(s.env_steps, 40);
    let rounds: Vec<u64> = log.train.iter().map(|t| t.1).step_by(2).collect();
    assert_eq!(rounds, vec![10, 25]);
    assert_eq!(log.train.len(), 4);
    // a replay that cannot cut a sequence says so
    let r = common::point_replay(2, 5);
    assert!(!r.can_sample(7) && r.can_sample(5) && !r.can_sample(0));
}

#[test]
fn a_stop_request_checkpoints_and_the_run_resumes_from_it() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let (cfg, train) = (common::tiny_config(), common::tiny_train());
    let mut env = common::PointEnv::new(10);
    let mut eval_env = common::PointEnv::new(10);
    let spec = rlatte_envs::Env::spec(&env).clone();
    let mut t = DreamerTrainer::new(&cfg, &train, &spec, &dev).unwrap();
    let flag = rlatte_sac::StopFlag::new();
    flag.raise();
    t.set_stop_flag(flag);
    let mut sink = DirSink(dir.path().to_path_buf(), vec![]);
    let s = t
        .run(&mut env, &mut eval_env, &mut NoopDreamerObserver, &mut sink)
        .unwrap();
    assert!(s.interrupted);
    assert_eq!(sink.1, vec![(0, DreamerCheckpointKind::Interrupted)]);
    let ck = read_dreamer_checkpoint(&dir.path().join("step-0"), &dev, true).unwrap();
    let mut r = DreamerTrainer::resume(ck, &dev).unwrap();
    let s = r
        .run(
            &mut env,
            &mut eval_env,
            &mut NoopDreamerObserver,
            &mut rlatte_dreamer::NoopDreamerSink,
        )
        .unwrap();
    assert_eq!(s.env_steps, 120);
}

/// Raises a stop flag when a given training step has been reported.
struct StopAt(Log, rlatte_sac::StopFlag, u64);

impl DreamerObserver for StopAt {
    fn on_episode(&mut self, m: &rlatte_sac::EpisodeMetrics) {
        self.0.on_episode(m);
    }
    fn on_train_step(&mut self, m: &TrainStepMetrics, at: &StepCounter) {
        self.0.on_train_step(m, at);
        if m.train_step == self.2 {
            self.1.raise();
        }
    }
    fn on_eval(&mut self, m: &EvalMetrics) {
        self.0.on_eval(m);
    }
}

/// A stop raised inside a round (here after the first of the round's two
/// steps at env step 40, where an episode starts) checkpoints before the
/// round's second step rather than after the round, and the resumed run does
/// that step first and then continues exactly as the uninterrupted run: same
/// weights, replay and logged steps. The episode that had taken no env step
/// is started again from the same seed rather than dropped.
#[test]
fn a_stop_inside_a_round_checkpoints_before_the_next_step_and_resumes_exactly() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let (cfg, train) = (common::tiny_config(), common::tiny_train());
    let mut eval_env = common::PointEnv::new(10);
    let spec = rlatte_envs::Env::spec(&common::PointEnv::new(10)).clone();

    let mut full = DreamerTrainer::new(&cfg, &train, &spec, &dev).unwrap();
    let mut log = Log::default();
    full.run(
        &mut common::PointEnv::new(10),
        &mut eval_env,
        &mut log,
        &mut rlatte_dreamer::NoopDreamerSink,
    )
    .unwrap();

    let mut eval_env = common::PointEnv::new(10);
    let mut first = DreamerTrainer::new(&cfg, &train, &spec, &dev).unwrap();
    let flag = rlatte_sac::StopFlag::new();
    first.set_stop_flag(flag.clone());
    let mut stop = StopAt(Log::default(), flag, 4);
    let mut sink = DirSink(dir.path().to_path_buf(), vec![]);
    let s = first
        .run(
            &mut common::PointEnv::new(10),
            &mut eval_env,
            &mut stop,
            &mut sink,
        )
        .unwrap();
    assert!(s.interrupted);
    assert_eq!(s.env_steps, 40);
    // training steps 0..=4 ran (rounds at 20 and 30, the first step of 40's)
    assert_eq!(stop.0.train, log.train[..5].to_vec());
    assert_eq!(
        sink.1,
        vec![
            (40, DreamerCheckpointKind::Periodic),
            (40, DreamerCheckpointKind::Interrupted)
        ]
    );
    assert_eq!(first.state().round_steps_left, 1);
    assert_eq!(first.state().episodes, 4);

    let ck = read_dreamer_checkpoint(&dir.path().join("step-40"), &dev, true).unwrap();
    assert_eq!(ck.meta.state.round_steps_left, 1);
    let mut resumed = DreamerTrainer::resume(ck, &dev).unwrap();
    let mut log2 = Log::default();
    resumed
        .run(
            &mut common::PointEnv::new(10),
            &mut eval_env,
            &mut log2,
            &mut rlatte_dreamer::NoopDreamerSink,
        )
        .unwrap();
    assert_eq!(log2.train, log.train[5..].to_vec());
    assert_eq!(log2.episodes + stop.0.episodes, log.episodes);
    tensors_equal(&full, &resumed);
    assert_eq!(full.replay(), resumed.replay());
    assert_eq!(resumed.state().round_steps_left, 0);
}

#[test]
fn checkpoints_of_another_version_or_without_replay_are_clear_errors() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let (cfg, train) = (common::tiny_config(), common::tiny_train());
    let spec = rlatte_envs::Env::spec(&common::PointEnv::new(10)).clone();
    let t = DreamerTrainer::new(&cfg, &train, &spec, &dev).unwrap();
    let ck = DreamerCheckpoint {
        dreamer: &cfg,
        train: &train,
        spec: &spec,
        agent: t.agent(),
        state: t.state(),
        replay: None,
    };
    let path = dir.path().join("ck");
    write_dreamer_checkpoint(&ck, DreamerCheckpointKind::Final, &path).unwrap();
    let loaded = read_dreamer_checkpoint(&path, &dev, true).unwrap();
    let e = DreamerTrainer::resume(loaded, &dev).unwrap_err();
    assert!(e.to_string().contains("no replay"), "{e}");
    let state = path.join("state.ron");
    let text = std::fs::read_to_string(&state).unwrap();
    std::fs::write(
        &state,
        text.replace("format_version: 1", "format_version: 9"),
    )
    .unwrap();
    let e = read_dreamer_checkpoint(&path, &dev, true).unwrap_err();
    assert!(
        matches!(&e, DreamerError::BadFile { path, reason } if path == &state && reason.contains("version 9")),
        "{e}"
    );
    // a hostile network size, a huge file and non-UTF-8 bytes: errors naming
    // state.ron, before anything is built or allocated
    let units = format!("units: {},", cfg.units);
    assert!(text.contains(&units));
    std::fs::write(&state, text.replace(&units, "units: 1099511627776,")).unwrap();
    let e = read_dreamer_checkpoint(&path, &dev, true).unwrap_err();
    assert!(
        matches!(&e, DreamerError::BadFile { path, reason } if path == &state && reason.contains("`units`")),
        "{e}"
    );
    std::fs::File::create(&state)
        .unwrap()
        .set_len(17 << 20)
        .unwrap();
    let e = read_dreamer_checkpoint(&path, &dev, true).unwrap_err();
    assert!(e.to_string().contains("bytes, more than"), "{e}");
    std::fs::write(&state, [0xffu8, 0xfe, 0x00]).unwrap();
    let e = read_dreamer_checkpoint(&path, &dev, true).unwrap_err();
    assert!(e.to_string().contains("UTF-8"), "{e}");
    std::fs::write(path.join("agent.safetensors"), b"garbage").unwrap();
    std::fs::write(&state, text).unwrap();
    let e = read_dreamer_checkpoint(&path, &dev, true).unwrap_err();
    assert!(e.to_string().contains("agent.safetensors"), "{e}");
}

#[test]
fn short_episodes_are_skipped_and_none_long_enough_is_an_error() {
    let mut replay = common::point_replay(2, 3); // 4 observations each
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let e = replay.sample(2, 6, &mut rng).unwrap_err();
    assert!(
        matches!(
            e,
            DreamerError::NotEnoughData {
                need: 6,
                episodes: 2,
                longest: 4
            }
        ),
        "{e}"
    );
    let long = common::point_replay(1, 9);
    replay.add(long.episodes()[0].clone()).unwrap();
    let b = replay.sample(16, 6, &mut rng).unwrap();
    // Every sequence comes from the one long episode: rewards match a window of it.
    let ep = &replay.episodes()[2];
    for s in 0..16 {
        let seq = &b.rewards[s * 6..(s + 1) * 6];
        assert!(ep.rewards.windows(6).any(|w| w == seq));
    }
    assert_eq!(b.frames.len(), 16 * 6 * 3 * 64 * 64);
}

#[test]
fn replay_files_round_trip_and_every_truncation_or_bad_header_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut small = EpisodeReplay::new(12, 2).unwrap();
    for n in [3usize, 1] {
        small
            .add(rlatte_dreamer::Episode {
                frames: (0..n * 12).map(|i| i as u8).collect(),
                actions: (0..n * 2).map(|i| i as f32 * 0.5).collect(),
                rewards: (0..n).map(|i| i as f32).collect(),
            })
            .unwrap();
    }
    let path = dir.path().join("replay.bin");
    small.save(&path).unwrap();
    assert_eq!(EpisodeReplay::load(&path).unwrap(), small);
    let bytes = std::fs::read(&path).unwrap();
    let bad = dir.path().join("bad.bin");
    let mut tried = 0;
    for cut in 0..bytes.len() {
        std::fs::write(&bad, &bytes[..cut]).unwrap();
        let e = EpisodeReplay::load(&bad).unwrap_err();
        assert!(
            matches!(&e, DreamerError::BadFile { path, .. } if path == &bad),
            "{cut}: {e}"
        );
        tried += 1;
    }
    // Huge counts in every u64 field of the header and of the first episode.
    for offset in [12usize, 20, 28, 36] {
        for v in [u64::MAX, 1 << 40, 0] {
            let mut b = bytes.clone();
            b[offset..offset + 8].copy_from_slice(&v.to_le_bytes());
            std::fs::write(&bad, &b).unwrap();
            assert!(
                EpisodeReplay::load(&bad).is_err(),
                "offset {offset} value {v}"
            );
            tried += 1;
        }
    }
    // A non-finite reward and a wrong version.
    let mut b = bytes.clone();
    let last = b.len() - 4;
    b[last..].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    assert!(EpisodeReplay::load(&bad)
        .unwrap_err()
        .to_string()
        .contains("non-finite"));
    let mut b = bytes.clone();
    b[8] = 2;
    std::fs::write(&bad, &b).unwrap();
    assert!(EpisodeReplay::load(&bad)
        .unwrap_err()
        .to_string()
        .contains("version 2"));
    println!("replay reader: {} mutated files refused", tried + 2);
}

#[test]
fn eval_episode_is_the_trainers_evaluation_and_shows_every_frame() {
    let device = Device::Cpu;
    let (cfg, train) = (common::tiny_config(), common::tiny_train());
    let mut env = common::PointEnv::new(10);
    let spec = rlatte_envs::Env::spec(&env).clone();
    let mut trainer = DreamerTrainer::new(&cfg, &train, &spec, &device).unwrap();

    // The trainer's first evaluation is eval_episode from its first
    // evaluation seed with its evaluation stream's initial state.
    let seed = rlatte_sac::mix_seed(train.seed, 3, 0);
    let mut rng = trainer.state().eval_rng.restore();
    let mut frames: Vec<Vec<u8>> = Vec::new();
    let summary = rlatte_dreamer::eval_episode(trainer.agent(), &mut env, seed, &mut rng, |f| {
        frames.push(f.to_vec());
        Ok(())
    })
    .unwrap();
    let m = trainer.evaluate(&mut common::PointEnv::new(10)).unwrap();
    assert_eq!(m.returns, vec![summary.episode_return]);

    // One frame per action, before it: the reset's frame first, then each
    // step's but the last (the episode is over after it).
    assert_eq!(frames.len(), 10);
    assert_eq!(summary.steps, 10);
    let mut replayed = common::PointEnv::new(10);
    let first = rlatte_envs::Env::reset(&mut replayed, seed).unwrap();
    assert_eq!(&frames[0], first.observation.pixels.as_ref().unwrap());
    assert!(
        frames.windows(2).any(|w| w[0] != w[1]),
        "the point never moved"
    );

    // The same stream gives the same episode; an error from `each` ends it.
    let mut rng = trainer.state().eval_rng.restore();
    let again = rlatte_dreamer::eval_episode(trainer.agent(), &mut env, seed, &mut rng, |_| Ok(()))
        .unwrap();
    assert_eq!(again.episode_return, summary.episode_return);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut seen = 0;
    let err = rlatte_dreamer::eval_episode(trainer.agent(), &mut env, seed, &mut rng, |_| {
        seen += 1;
        if seen == 3 {
            Err(DreamerError::Input("stop here".into()))
        } else {
            Ok(())
        }
    })
    .unwrap_err();
    assert!(err.to_string().contains("stop here"), "{err}");
    assert_eq!(seen, 3);
}
