//! Behaviour cloning over rlatte-sac's saved replay files with rlatte-sac's
//! actor: a round trip of a tiny dataset (stacks, actions, episodes), clear
//! errors for truncated, wrong-version, foreign and state-only files and for
//! frames that do not fit the encoder, a mutation test of the dataset reader,
//! and a short BC run with the real actor (pixel and R-LAtte encoders) whose
//! validation NLL falls.

use std::path::Path;

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_bc::sac::{ReplayDataset, SacBcPolicy};
use rlatte_bc::synthetic::expert_action;
use rlatte_bc::{
    train_run, AugmentationKind, BcConfig, BcDataset, BcError, NoObserver, PixelShape, RunId, Split,
};
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig, RLatteConfig};
use rlatte_envs::Observation;
use rlatte_sac::{ReplayBuffer, ReplayConfig, ReplayLayout};

const FRAME: PixelShape = PixelShape {
    channels: 3,
    height: 20,
    width: 20,
};
const STACK: PixelShape = PixelShape {
    channels: 9,
    height: 20,
    width: 20,
};

/// Expected (stacked observation, action) of every stored transition.
type Expected = Vec<(Vec<u8>, Vec<f32>)>;

fn random_frame(rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut f = vec![0u8; FRAME.len()];
    let plane = FRAME.height * FRAME.width;
    for c in 0..3 {
        let level = rng.gen_range(0.1f32..0.9) * 255.0;
        for v in &mut f[c * plane..(c + 1) * plane] {
            *v = (level + rng.gen_range(-25.0f32..25.0)).clamp(0.0, 255.0) as u8;
        }
    }
    f
}

/// Episodes of random frames; the action of each step is the synthetic expert
/// applied to the stacked observation (oldest frame first, the first frame
/// repeated at the start). Returns the buffer and the expected (stack, action) list.
fn build(episodes: usize, len: usize, seed: u64) -> (ReplayBuffer, Expected) {
    let cfg = ReplayConfig {
        capacity: episodes * len,
        frame_stack: 3,
        frame_headroom: 0.5,
    };
    let layout = ReplayLayout {
        frame: Some(FRAME),
        state_dim: 0,
        action_dim: 2,
    };
    let mut buf = ReplayBuffer::new(&cfg, layout).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut expected = Vec::new();
    for _ in 0..episodes {
        let first = random_frame(&mut rng);
        buf.start_episode(&Observation {
            state: vec![],
            pixels: Some(first.clone()),
        })
        .unwrap();
        let mut frames = vec![first.clone(), first.clone(), first];
        for t in 0..len {
            let stack: Vec<u8> = frames[frames.len() - 3..].concat();
            let action = expert_action(&stack, STACK);
            let next = random_frame(&mut rng);
            let obs = Observation {
                state: vec![],
                pixels: Some(next.clone()),
            };
            buf.push(&action, 1.0, &obs, false, t + 1 == len).unwrap();
            frames.push(next);
            expected.push((stack, action));
        }
    }
    (buf, expected)
}

fn saved(dir: &Path, episodes: usize, len: usize) -> (std::path::PathBuf, Expected) {
    let (buf, expected) = build(episodes, len, 5);
    let path = dir.join("data.replay");
    buf.save(&path).unwrap();
    (path, expected)
}

fn tiny(encoder: EncoderConfig, input: PixelShape, seed: u64) -> SacBcPolicy {
    SacBcPolicy::new(
        encoder,
        vec![32],
        input,
        2,
        seed,
        rlatte_nn::kernels::Compute::F32,
        &Device::Cpu,
    )
    .unwrap()
}

fn tiny_pixel() -> EncoderConfig {
    EncoderConfig::Pixel(PixelEncoderConfig {
        num_filters: 4,
        feature_dim: 16,
        ..Default::default()
    })
}

#[test]
fn replay_file_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let (path, expected) = saved(dir.path(), 3, 5);
    let data = ReplayDataset::load(&path).unwrap();
    assert_eq!(data.len(), 15);
    assert_eq!(data.obs_shape(), STACK);
    assert_eq!(data.action_dim(), 2);
    assert_eq!(data.num_episodes(), 3);
    assert_eq!(
        (0..15).map(|i| data.episode(i)).collect::<Vec<_>>(),
        [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2]
    );
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    for (i, (stack, action)) in expected.iter().enumerate() {
        obs.clear();
        act.clear();
        data.append(i, &mut obs, &mut act).unwrap();
        assert_eq!(&obs, stack, "stack of transition {i}");
        assert_eq!(&act, action, "action of transition {i}");
    }
    // Batched reads agree with single ones.
    obs.clear();
    act.clear();
    data.append_batch(&[7, 2], &mut obs, &mut act).unwrap();
    assert_eq!(obs, [expected[7].0.clone(), expected[2].0.clone()].concat());
    let mut only = Vec::new();
    data.append_actions(&[7, 2], &mut only).unwrap();
    assert_eq!(
        only,
        [expected[7].1.clone(), expected[2].1.clone()].concat()
    );
    assert!(data.append_actions(&[15], &mut only).is_err());
}

#[test]
fn bad_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), 2, 4);
    let bytes = std::fs::read(&path).unwrap();

    let truncated = dir.path().join("truncated.replay");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let e = ReplayDataset::load(&truncated)
        .err()
        .expect("truncated file must fail");
    assert!(matches!(e, BcError::Sac(_)), "{e}");
    assert!(e.to_string().contains("truncated.replay"), "{e}");

    let mut wrong = bytes.clone();
    wrong[8..16].copy_from_slice(&99u64.to_le_bytes());
    let versioned = dir.path().join("v99.replay");
    std::fs::write(&versioned, &wrong).unwrap();
    let e = ReplayDataset::load(&versioned)
        .err()
        .expect("wrong version must fail");
    assert!(e.to_string().contains("version"), "{e}");

    let foreign = dir.path().join("foreign.replay");
    std::fs::write(&foreign, b"this is not a replay buffer at all").unwrap();
    let e = ReplayDataset::load(&foreign)
        .err()
        .expect("foreign file must fail");
    assert!(e.to_string().contains("magic"), "{e}");

    let e = ReplayDataset::load(&dir.path().join("missing.replay"))
        .err()
        .expect("missing file must fail");
    assert!(e.to_string().contains("missing.replay"), "{e}");

    // A state-only buffer cannot feed a pixel encoder.
    let cfg = ReplayConfig {
        capacity: 4,
        frame_stack: 3,
        frame_headroom: 0.5,
    };
    let mut buf = ReplayBuffer::new(
        &cfg,
        ReplayLayout {
            frame: None,
            state_dim: 2,
            action_dim: 1,
        },
    )
    .unwrap();
    buf.start_episode(&Observation {
        state: vec![0.0; 2],
        pixels: None,
    })
    .unwrap();
    buf.push(
        &[0.0],
        0.0,
        &Observation {
            state: vec![0.0; 2],
            pixels: None,
        },
        false,
        true,
    )
    .unwrap();
    let e = ReplayDataset::from_buffer(buf)
        .err()
        .expect("state-only buffer must fail");
    assert!(e.to_string().contains("no pixels"), "{e}");
}

#[test]
fn frames_that_do_not_fit_the_encoder_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), 4, 4);
    let data = ReplayDataset::load(&path).unwrap();
    let cfg = BcConfig {
        batch_size: 8,
        epochs: 1,
        ..BcConfig::default()
    };
    let split = Split::new(&data, cfg.validation, 0).unwrap();
    let run = RunId { lr: 3e-4, seed: 0 };
    // An encoder for 2 stacked frames.
    let p = tiny(
        tiny_pixel(),
        PixelShape {
            channels: 6,
            ..STACK
        },
        0,
    );
    let e = train_run(&cfg, run, &p, &data, &split, &mut NoObserver)
        .err()
        .unwrap();
    assert!(matches!(e, BcError::ObservationShape { .. }), "{e}");
    // An encoder for larger frames than stored.
    let p = tiny(
        tiny_pixel(),
        PixelShape {
            height: 24,
            width: 24,
            ..STACK
        },
        0,
    );
    let e = train_run(&cfg, run, &p, &data, &split, &mut NoObserver)
        .err()
        .unwrap();
    assert!(e.to_string().contains("smaller"), "{e}");
    // Random crop with frames already at the encoder size.
    let p = tiny(tiny_pixel(), STACK, 0);
    let crop = BcConfig {
        augmentation: AugmentationKind::Crop,
        ..cfg.clone()
    };
    let e = train_run(&crop, run, &p, &data, &split, &mut NoObserver)
        .err()
        .unwrap();
    assert!(e.to_string().contains("random crop"), "{e}");
}

#[test]
fn sac_actor_learns_from_a_replay_file() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), 10, 20);
    let data = ReplayDataset::load(&path).unwrap();
    let cfg = BcConfig {
        batch_size: 16,
        epochs: 6,
        lr: 1e-3,
        seeds: vec![0],
        ..BcConfig::default()
    };
    let split = Split::new(&data, cfg.validation, 0).unwrap();
    assert_eq!(split.validation.len(), 20, "one whole episode held out");
    let rlatte = EncoderConfig::RLatte(RLatteConfig {
        frame_filters: 4,
        num_filters: 4,
        feature_dim: 16,
        ..Default::default()
    });
    for (encoder, aug, input) in [
        (tiny_pixel(), AugmentationKind::None, STACK),
        (
            tiny_pixel(),
            AugmentationKind::Crop,
            PixelShape {
                height: 16,
                width: 16,
                ..STACK
            },
        ),
        (rlatte, AugmentationKind::None, STACK),
    ] {
        let policy = tiny(encoder, input, 1);
        let c = BcConfig {
            augmentation: aug,
            ..cfg.clone()
        };
        let report = train_run(
            &c,
            RunId { lr: c.lr, seed: 0 },
            &policy,
            &data,
            &split,
            &mut NoObserver,
        )
        .unwrap();
        let (start, end) = (report.history[0].val_nll, report.final_val_nll());
        eprintln!(
            "{encoder:?} {aug:?}: val_nll {start:.2} -> {end:.2}, mse {:.4} -> {:.4}",
            report.history[0].val_mse,
            report.final_val_mse()
        );
        assert!(
            end.is_finite() && end < start - 1.0,
            "{encoder:?} {aug:?}: val NLL {start} -> {end}"
        );
    }
}

/// Every truncation and 512 random 1-3 byte corruptions of a dataset file:
/// a dataset whose every transition can be read, or an error naming the
/// file, never a panic.
#[test]
fn truncated_and_corrupted_datasets_are_errors_not_panics() {
    use rlatte_testkit::TestCaseError;
    let dir = tempfile::tempdir().unwrap();
    let (good, _) = saved(dir.path(), 2, 3);
    let bytes = std::fs::read(&good).unwrap();
    let path = dir.path().join("mutant.replay");
    let load = |b: &[u8]| -> Result<bool, String> {
        // a new file each time: ext4 flushes a truncated-and-rewritten one on close
        let _ = std::fs::remove_file(&path);
        std::fs::write(&path, b).unwrap();
        match ReplayDataset::load(&path) {
            Ok(d) => {
                let all: Vec<usize> = (0..d.len()).collect();
                let (mut obs, mut actions) = (Vec::new(), Vec::new());
                d.append_batch(&all, &mut obs, &mut actions)
                    .map_err(|e| e.to_string())?;
                let s = d.obs_shape();
                if obs.len() != d.len() * s.channels * s.height * s.width {
                    return Err(format!(
                        "{} bytes of stacks for {} transitions",
                        obs.len(),
                        d.len()
                    ));
                }
                let _ = d.num_episodes();
                Ok(true)
            }
            Err(e) if e.to_string().contains("mutant.replay") => Ok(false),
            Err(e) => Err(format!("the error names no file: {e}")),
        }
    };
    for cut in 0..bytes.len() {
        assert_eq!(load(&bytes[..cut]), Ok(false), "cut at {cut}");
    }
    let read = std::cell::Cell::new(0usize);
    let tried = rlatte_testkit::corrupted_copies(&bytes, 512, |b| {
        let ok = load(b).map_err(TestCaseError::fail)?;
        read.set(read.get() + ok as usize);
        Ok(())
    });
    println!(
        "BC dataset ({} bytes): {} truncations, {tried} corrupted copies ({} still read)",
        bytes.len(),
        bytes.len(),
        read.get()
    );
    assert!(bytes.len() > 5000);
    assert_eq!(tried, 512);
}
