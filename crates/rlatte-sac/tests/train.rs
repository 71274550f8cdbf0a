//! Training-loop tests on a fake point-mass env: SAC:State learns (a threshold
//! random actions never reach), step accounting in env steps, a pixel run with
//! crop augmentation and a replay checkpoint, exact resume from a checkpoint,
//! a NaN reward stopping the run with a failure checkpoint, and mutated
//! checkpoint folders (state.ron, agent.safetensors, replay.bin) refused with
//! an error naming the file.

mod common;

use candle_core::Device;
use common::{random_returns, PointMass};
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig};
use rlatte_sac::checkpoint::read_checkpoint_dir;
use rlatte_sac::{
    Augmentation, CheckpointKind, DirCheckpointSink, EpisodeMetrics, EvalMetrics, NoopObserver,
    ObservationConfig, PixelObservationConfig, ReplayBuffer, ReplayConfig, SacConfig, SacError,
    StepCounter, TrainConfig, TrainObserver, Trainer, UpdateMetrics,
};

#[derive(Default)]
struct Recorder {
    episodes: Vec<EpisodeMetrics>,
    updates: Vec<UpdateMetrics>,
    /// Agent steps done when each update ran.
    update_steps: Vec<u64>,
    evals: Vec<EvalMetrics>,
}

impl TrainObserver for Recorder {
    fn on_episode(&mut self, m: &EpisodeMetrics) {
        self.episodes.push(*m);
    }
    fn on_update(&mut self, m: &UpdateMetrics, at: &StepCounter) {
        self.updates.push(*m);
        self.update_steps.push(at.agent_steps());
    }
    fn on_eval(&mut self, m: &EvalMetrics) {
        self.evals.push(m.clone());
    }
}

const EP: usize = 50;

#[test]
fn sac_state_learns_the_point_mass() {
    let threshold = -6.0;
    let random = random_returns(30, EP);
    let best_random = random.iter().cloned().fold(f64::MIN, f64::max);
    assert!(
        best_random < threshold,
        "random actions reach {best_random}: the task is too easy"
    );

    let sac = SacConfig {
        hidden_dims: vec![64, 64],
        batch_size: 64,
        ..SacConfig::state()
    };
    let train = TrainConfig {
        seed: 1,
        total_env_steps: 3000,
        init_steps: 500,
        eval_every_agent_steps: 1000,
        eval_episodes: 5,
        replay: ReplayConfig {
            capacity: 10_000,
            frame_stack: 1,
            frame_headroom: 0.1,
        },
        ..TrainConfig::default()
    };
    let (mut env, mut eval_env) = (PointMass::new(EP, false), PointMass::new(EP, false));
    let mut trainer = Trainer::new(&sac, &train, env_spec(&env), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(dir.path()).unwrap();
    let mut rec = Recorder::default();
    let summary = trainer
        .run(&mut env, &mut eval_env, &mut rec, &mut sink)
        .unwrap();
    assert_eq!(summary.agent_steps, 3000);
    assert_eq!(rec.updates.len(), 2500);
    // one update before acting at each agent step from init_steps on
    assert_eq!(rec.update_steps, (500..3000).collect::<Vec<u64>>());
    assert_eq!(rec.episodes.len(), 60);
    let evals: Vec<f64> = rec.evals.iter().map(|e| e.mean_return).collect();
    assert_eq!(
        rec.evals.iter().map(|e| e.agent_steps).collect::<Vec<_>>(),
        vec![0, 1000, 2000, 3000]
    );
    let last = *evals.last().unwrap();
    eprintln!("point mass: eval returns {evals:?}, best random {best_random}");
    assert!(
        last > threshold,
        "evaluation returns {evals:?} (random best {best_random})"
    );
    assert!(rec.updates.iter().all(|u| u.critic_loss.is_finite()));
}

fn env_spec(env: &PointMass) -> &rlatte_envs::EnvSpec {
    rlatte_envs::Env::spec(env)
}

/// A tiny SAC:State agent and a 100-env-step run with `init_steps` random
/// steps, no periodic evaluation and no replay in checkpoints.
fn tiny_state_run(init_steps: u64) -> (SacConfig, TrainConfig) {
    let sac = SacConfig {
        hidden_dims: vec![8],
        batch_size: 8,
        ..SacConfig::state()
    };
    let train = TrainConfig {
        total_env_steps: 100,
        init_steps,
        eval_every_agent_steps: 1000,
        eval_episodes: 1,
        checkpoint_replay: false,
        replay: ReplayConfig {
            capacity: 100,
            frame_stack: 1,
            frame_headroom: 0.1,
        },
        ..TrainConfig::default()
    };
    (sac, train)
}

#[test]
fn budget_counts_env_steps() {
    let (sac, train) = tiny_state_run(5);
    let train = TrainConfig {
        action_repeat: 8,
        ..train
    };
    let (mut env, mut eval_env) = (PointMass::new(EP, false), PointMass::new(EP, false));
    let mut trainer = Trainer::new(&sac, &train, env_spec(&env), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(dir.path()).unwrap();
    let mut rec = Recorder::default();
    let s = trainer
        .run(&mut env, &mut eval_env, &mut rec, &mut sink)
        .unwrap();
    assert_eq!((s.agent_steps, s.env_steps), (13, 104));
    assert_eq!(rec.updates.len(), 8);
    assert_eq!(rec.evals.len(), 2); // step 0 and the end
}

fn pixel_setup() -> (SacConfig, TrainConfig) {
    let sac = SacConfig {
        observation: ObservationConfig::Pixels(PixelObservationConfig {
            encoder: EncoderConfig::Pixel(PixelEncoderConfig {
                num_filters: 4,
                num_layers: 2,
                feature_dim: 8,
                tanh: true,
            }),
            augmentation: Augmentation::Crop { size: 12 },
        }),
        hidden_dims: vec![16],
        batch_size: 8,
        ..SacConfig::default()
    };
    let train = TrainConfig {
        seed: 3,
        total_env_steps: 150,
        init_steps: 50,
        eval_every_agent_steps: 100,
        eval_episodes: 2,
        checkpoint_every_agent_steps: Some(50),
        replay: ReplayConfig {
            capacity: 1000,
            ..ReplayConfig::default()
        },
        ..TrainConfig::default()
    };
    (sac, train)
}

#[test]
fn pixel_run_with_crop_writes_checkpoints_with_replay() {
    let (sac, train) = pixel_setup();
    let (mut env, mut eval_env) = (PointMass::new(EP, true), PointMass::new(EP, true));
    let mut trainer = Trainer::new(&sac, &train, env_spec(&env), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(dir.path()).unwrap();
    let mut rec = Recorder::default();
    trainer
        .run(&mut env, &mut eval_env, &mut rec, &mut sink)
        .unwrap();
    assert_eq!(rec.updates.len(), 100);
    assert_eq!(
        rec.evals.iter().map(|e| e.agent_steps).collect::<Vec<_>>(),
        vec![0, 100, 150]
    );
    let names: Vec<String> = sink
        .written()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        vec![
            "step-0000000050",
            "step-0000000100",
            "step-0000000150",
            "final"
        ]
    );
    assert_eq!(
        DirCheckpointSink::latest(dir.path()).unwrap().unwrap(),
        dir.path().join("final")
    );
    let replay = ReplayBuffer::load(&dir.path().join("final/replay.bin")).unwrap();
    assert_eq!(replay.len(), 150);
    assert_eq!(replay.stacked_shape().unwrap().channels, 9);
    // No temporary folder is left behind.
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains("tmp")));
    // A pixel env returning stacked frames is refused with a clear message.
    let mut stacked = PointMass::new(EP, true);
    let spec = {
        let mut s = env_spec(&stacked).clone();
        s.pixels.as_mut().unwrap().channels = 9;
        s
    };
    let err = Trainer::new(&sac, &train, &spec, &Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("FrameStack"), "{err}");
    let _ = &mut stacked;
}

#[test]
fn resume_from_a_checkpoint_continues_the_run_exactly() {
    let (sac, train) = pixel_setup();
    let run_full = |dir: &std::path::Path| {
        let (mut env, mut eval_env) = (PointMass::new(EP, true), PointMass::new(EP, true));
        let mut trainer = Trainer::new(&sac, &train, env_spec(&env), &Device::Cpu).unwrap();
        let mut sink = DirCheckpointSink::new(dir).unwrap();
        let mut rec = Recorder::default();
        trainer
            .run(&mut env, &mut eval_env, &mut rec, &mut sink)
            .unwrap();
        (trainer, rec)
    };
    let dir_a = tempfile::tempdir().unwrap();
    let (full, rec_a) = run_full(dir_a.path());

    let ckpt = read_checkpoint_dir(&dir_a.path().join("step-0000000100"), &Device::Cpu).unwrap();
    assert_eq!(ckpt.meta.kind, CheckpointKind::Periodic);
    let (mut env, mut eval_env) = (PointMass::new(EP, true), PointMass::new(EP, true));
    let mut resumed = Trainer::resume(ckpt, env_spec(&env), &Device::Cpu).unwrap();
    assert_eq!(resumed.state().counter.agent_steps(), 100);
    let dir_b = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(dir_b.path()).unwrap();
    let mut rec_b = Recorder::default();
    resumed
        .run(&mut env, &mut eval_env, &mut rec_b, &mut sink)
        .unwrap();

    // The updates after step 100 and the final evaluation match bit for bit.
    let tail_a: Vec<_> = rec_a
        .updates
        .iter()
        .filter(|u| u.update >= 50)
        .cloned()
        .collect();
    assert_eq!(tail_a.len(), 50);
    assert_eq!(rec_b.updates, tail_a);
    assert_eq!(rec_b.evals.last(), rec_a.evals.last());
    let (ta, tb) = (
        full.agent().state_tensors().unwrap(),
        resumed.agent().state_tensors().unwrap(),
    );
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, a) in &ta {
        let b = &tb[k];
        let d = (a.to_dtype(candle_core::DType::F64).unwrap()
            - b.to_dtype(candle_core::DType::F64).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
        assert_eq!(d, 0.0, "{k} differs after resume");
    }
}

#[test]
fn nan_reward_stops_the_run_with_a_failure_checkpoint() {
    let sac = SacConfig {
        hidden_dims: vec![8],
        batch_size: 16,
        ..SacConfig::state()
    };
    let train = TrainConfig {
        total_env_steps: 400,
        init_steps: 100,
        eval_every_agent_steps: 1000,
        eval_episodes: 1,
        replay: ReplayConfig {
            capacity: 1000,
            frame_stack: 1,
            frame_headroom: 0.1,
        },
        ..TrainConfig::default()
    };
    let (mut env, mut eval_env) = (PointMass::new(EP, false), PointMass::new(EP, false));
    env.nan_after = Some(120);
    let mut trainer = Trainer::new(&sac, &train, env_spec(&env), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(dir.path()).unwrap();
    let err = trainer
        .run(&mut env, &mut eval_env, &mut NoopObserver, &mut sink)
        .unwrap_err();
    let SacError::NonFinite {
        update, quantity, ..
    } = err
    else {
        panic!("expected NonFinite, got {err}")
    };
    assert_eq!(quantity, "critic_loss");
    assert!(update >= 20, "update {update}");
    let failure = sink.written().last().unwrap().clone();
    assert!(failure
        .file_name()
        .unwrap()
        .to_string_lossy()
        .starts_with("failure-"));
    let ckpt = read_checkpoint_dir(&failure, &Device::Cpu).unwrap();
    match &ckpt.meta.kind {
        CheckpointKind::Failure(r) => {
            assert_eq!(r.update, update);
            assert_eq!(r.batch_positions.len(), 16);
            // The saved replay lets one rebuild the offending batch: it holds a NaN reward.
            let replay = ckpt.replay.as_ref().unwrap();
            let mut out = rlatte_sac::SampleBuffers::default();
            replay.gather_into(&r.batch_positions, &mut out).unwrap();
            assert!(out.reward.iter().any(|x| x.is_nan()));
        }
        k => panic!("expected a failure checkpoint, got {k:?}"),
    }
}

/// A sink that keeps nothing (the mutation test resumes runs it throws away).
struct Discard;

impl rlatte_sac::CheckpointSink for Discard {
    fn save(&mut self, _: &rlatte_sac::Checkpoint<'_>, _: &CheckpointKind) -> Result<(), SacError> {
        Ok(())
    }
}

/// Every truncation of `state.ron` and `agent.safetensors` (so every section
/// boundary: RON fields, the safetensors length word, JSON header and tensor
/// data), huge counts and a wrong version in `state.ron`, a huge safetensors
/// header length, and random 1-3 byte corruptions of all three files.
/// Reading is an error naming the file, or a checkpoint that resumes (or is
/// refused by `Trainer::resume` with an error naming a file) and then trains
/// for a few steps; never a panic or an abort.
#[test]
fn truncated_corrupted_and_huge_checkpoint_files_are_errors_not_panics() {
    use rlatte_testkit::TestCaseError;
    let sac = SacConfig {
        hidden_dims: vec![8],
        batch_size: 8,
        ..SacConfig::state()
    };
    let train = TrainConfig {
        total_env_steps: 30,
        init_steps: 10,
        eval_every_agent_steps: 1000,
        eval_episodes: 1,
        replay: ReplayConfig {
            capacity: 40,
            frame_stack: 1,
            frame_headroom: 0.1,
        },
        ..TrainConfig::default()
    };
    let (mut env, mut eval_env) = (PointMass::new(10, false), PointMass::new(10, false));
    let spec = env_spec(&env).clone();
    let mut trainer = Trainer::new(&sac, &train, &spec, &Device::Cpu).unwrap();
    let root = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(root.path()).unwrap();
    trainer
        .run(&mut env, &mut eval_env, &mut NoopObserver, &mut sink)
        .unwrap();
    let good = root.path().join("final");
    let files = ["state.ron", "agent.safetensors", "replay.bin"];
    let originals: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(good.join(f)).unwrap())
        .collect();
    let mutant = root.path().join("mutant");
    std::fs::create_dir_all(&mutant).unwrap();
    // New files each time: ext4 flushes a truncated-and-rewritten file on
    // close, which would make thousands of rewrites take seconds.
    let put = |f: &str, b: &[u8]| {
        let _ = std::fs::remove_file(mutant.join(f));
        std::fs::write(mutant.join(f), b).unwrap();
    };
    let reset = || {
        for (f, b) in files.iter().zip(&originals) {
            put(f, b);
        }
    };
    let loaded = std::cell::Cell::new(0usize);
    // Read the mutant folder and, if that works, resume and train 10 more
    // agent steps; an error must name one of the checkpoint's files.
    let check = |file: &str, bytes: &[u8]| -> Result<(), String> {
        put(file, bytes);
        let named = |e: &SacError| {
            let m = e.to_string();
            if files.iter().any(|f| m.contains(&format!("mutant/{f}"))) {
                Ok(())
            } else {
                Err(format!("{file}: the error names no file: {m}"))
            }
        };
        let result = match read_checkpoint_dir(&mutant, &Device::Cpu) {
            Err(e) => named(&e),
            Ok(ckpt) => match Trainer::resume(ckpt, &spec, &Device::Cpu) {
                Err(e) => named(&e),
                Ok(mut t) => {
                    loaded.set(loaded.get() + 1);
                    let steps = t.state().counter.env_steps();
                    t.set_total_env_steps(steps + 10);
                    let (mut env, mut eval_env) =
                        (PointMass::new(10, false), PointMass::new(10, false));
                    // non-finite losses from corrupted weights are errors too
                    let _ = t.run(&mut env, &mut eval_env, &mut NoopObserver, &mut Discard);
                    Ok(())
                }
            },
        };
        reset();
        result
    };
    reset();
    check("state.ron", &originals[0]).unwrap();
    assert_eq!(loaded.get(), 1);

    let mut truncations = 0;
    for (f, b) in files.iter().zip(&originals).take(2) {
        for cut in 0..b.len() {
            check(f, &b[..cut]).unwrap();
            truncations += 1;
        }
    }
    assert_eq!(loaded.get(), 1, "a truncated checkpoint was read");

    // Huge counts, sizes and a wrong version in state.ron.
    let state = String::from_utf8(originals[0].clone()).unwrap();
    let mut edits = 0;
    for (from, to) in [
        ("format_version: 1", "format_version: 2"),
        ("hidden_dims: [\n", "hidden_dims: [1099511627776,\n"),
        ("batch_size: 8", "batch_size: 1099511627776"),
        ("capacity: 40", "capacity: 1099511627776"),
        ("capacity: 40", "capacity: 0"),
        ("frame_stack: 1", "frame_stack: 100000"),
        ("frame_headroom: 0.1", "frame_headroom: 1e300"),
        ("eval_episodes: 1", "eval_episodes: 99999999999999999999999"),
    ] {
        assert!(state.contains(from), "{from} not in\n{state}");
        let e = check("state.ron", state.replacen(from, to, 1).as_bytes());
        assert!(e.is_ok(), "{to}: {e:?}");
        edits += 1;
    }
    std::fs::write(
        mutant.join("state.ron"),
        state.replacen("format_version: 1", "format_version: 2", 1),
    )
    .unwrap();
    let e = read_checkpoint_dir(&mutant, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("version 2") && e.contains("state.ron"), "{e}");
    reset();
    // A safetensors header length far beyond the file.
    for len in [u64::MAX, 1 << 40, originals[1].len() as u64] {
        let mut b = originals[1].clone();
        b[..8].copy_from_slice(&len.to_le_bytes());
        check("agent.safetensors", &b).unwrap();
        edits += 1;
    }
    // An oversized state.ron is refused before it is read.
    let f = std::fs::File::create(mutant.join("state.ron")).unwrap();
    f.set_len(1 << 30).unwrap(); // sparse
    let e = read_checkpoint_dir(&mutant, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("state.ron") && e.contains("bytes"), "{e}");
    reset();

    let mut tried = [0usize; 3];
    for (i, (f, b)) in files.iter().zip(&originals).enumerate() {
        tried[i] =
            rlatte_testkit::corrupted_copies(b, 256, |m| check(f, m).map_err(TestCaseError::fail));
    }
    println!(
        "checkpoint ({} + {} + {} bytes): {truncations} truncations, {edits} hostile values, \
         {tried:?} corrupted state.ron / agent.safetensors / replay.bin ({} resumed and trained)",
        originals[0].len(),
        originals[1].len(),
        originals[2].len(),
        loaded.get()
    );
    assert!(truncations > 2000, "{truncations}");
    assert_eq!(edits, 11);
    assert_eq!(tried, [256; 3]);
}

/// `latest` names one folder inside the checkpoint root: a path out of it,
/// an empty or an oversized file is an error naming `latest`.
#[test]
fn a_hostile_latest_file_is_an_error_naming_it() {
    let root = tempfile::tempdir().unwrap();
    let latest = root.path().join("latest");
    assert_eq!(DirCheckpointSink::latest(root.path()).unwrap(), None);
    std::fs::write(&latest, "step-0000000100\n").unwrap();
    assert_eq!(
        DirCheckpointSink::latest(root.path()).unwrap(),
        Some(root.path().join("step-0000000100"))
    );
    for bad in ["../../etc", "/etc", "", "a/b", "."] {
        std::fs::write(&latest, bad).unwrap();
        let e = DirCheckpointSink::latest(root.path())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("latest") && e.contains("not the name"),
            "{bad}: {e}"
        );
    }
    std::fs::write(&latest, b"\xff\xfe").unwrap();
    let e = DirCheckpointSink::latest(root.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not UTF-8"), "{e}");
    std::fs::File::create(&latest)
        .unwrap()
        .set_len(1 << 30)
        .unwrap(); // sparse
    let e = DirCheckpointSink::latest(root.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains("latest") && e.contains("bytes"), "{e}");
    // a link to an endless file reports no size: it is refused after 257 bytes
    #[cfg(unix)]
    {
        std::fs::remove_file(&latest).unwrap();
        std::os::unix::fs::symlink("/dev/zero", &latest).unwrap();
        let e = DirCheckpointSink::latest(root.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains("latest") && e.contains("256 bytes"), "{e}");
    }
}

/// The agent step of a checkpoint folder comes from its `step-<n>` name.
#[test]
fn checkpoint_folder_names_give_their_agent_step() {
    let of = |n: &str| DirCheckpointSink::agent_steps_of(&std::path::Path::new("ck").join(n));
    assert_eq!(of("step-0000000100"), Some(100));
    assert_eq!(of("step-7"), Some(7));
    for bad in [
        "final",
        "failure-0000000003",
        "step-",
        "step-+1",
        "step-1x",
        "step-99999999999999999999999",
    ] {
        assert_eq!(of(bad), None, "{bad}");
    }
}

/// A point mass whose spec promises episodes of 5 agent steps but which never
/// ends one (it truncates only after 1,000).
struct Endless {
    inner: PointMass,
    spec: rlatte_envs::EnvSpec,
}

impl Endless {
    fn new() -> Self {
        let inner = PointMass::new(1000, false);
        let mut spec = env_spec(&inner).clone();
        spec.max_episode_steps = 5;
        Self { inner, spec }
    }
}

impl rlatte_envs::Env for Endless {
    fn spec(&self) -> &rlatte_envs::EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64) -> Result<rlatte_envs::TimeStep, rlatte_envs::EnvError> {
        self.inner.reset(seed)
    }
    fn step(&mut self, a: &[f32]) -> Result<rlatte_envs::TimeStep, rlatte_envs::EnvError> {
        self.inner.step(a)
    }
    fn set_render(&mut self, on: bool) {
        self.inner.set_render(on)
    }
}

/// An env that runs past its spec's episode length is the same error in the
/// evaluation (through rlatte-envs' episode runner) and in the training loop.
#[test]
fn an_episode_past_max_episode_steps_is_an_error_in_evaluation_and_training() {
    use rlatte_envs::EnvError;
    let (sac, train) = tiny_state_run(50);
    let mut endless = Endless::new();
    let mut trainer = Trainer::new(&sac, &train, &endless.spec, &Device::Cpu).unwrap();
    let too_long = |e: SacError| {
        assert!(
            matches!(
                &e,
                SacError::Env(EnvError::EpisodeTooLong { steps: 6, max: 5, env }) if env == "point_mass_1d"
            ),
            "{e:?}"
        );
    };
    too_long(trainer.evaluate(&mut endless).unwrap_err());
    // training: the evaluation env is a normal one, the training env is not
    let mut eval_env = PointMass::new(5, false);
    let dir = tempfile::tempdir().unwrap();
    let mut sink = DirCheckpointSink::new(dir.path()).unwrap();
    let mut rec = Recorder::default();
    too_long(
        trainer
            .run(&mut endless, &mut eval_env, &mut rec, &mut sink)
            .unwrap_err(),
    );
}
