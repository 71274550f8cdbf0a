//! Replay buffer tests: stacks at episode starts, next-observation alignment,
//! termination/truncation flags, bytes per transition, ring overwrite and the
//! on-disk format.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_envs::{Observation, PixelShape};
use rlatte_sac::{ReplayBuffer, ReplayConfig, ReplayLayout, SacError, SampleBuffers};

/// A 1×1×2 frame encoding (episode, step); the state is [episode, step].
fn obs(ep: u8, step: u8) -> Observation {
    Observation {
        state: vec![ep as f32, step as f32],
        pixels: Some(vec![ep, step]),
    }
}

fn layout() -> ReplayLayout {
    ReplayLayout {
        frame: Some(PixelShape {
            channels: 1,
            height: 1,
            width: 2,
        }),
        state_dim: 2,
        action_dim: 1,
    }
}

fn cfg(capacity: usize, headroom: f64) -> ReplayConfig {
    ReplayConfig {
        capacity,
        frame_stack: 3,
        frame_headroom: headroom,
    }
}

/// Frames of sample `i` of a stacked pixel buffer as (ep, step) pairs, oldest first.
fn stack_of(px: &[u8], i: usize) -> Vec<(u8, u8)> {
    px[i * 6..(i + 1) * 6]
        .chunks(2)
        .map(|c| (c[0], c[1]))
        .collect()
}

/// Episode `ep` of `len` steps; the last step is terminated or truncated.
fn run_episode(buf: &mut ReplayBuffer, ep: u8, len: u8, terminated: bool) {
    buf.start_episode(&obs(ep, 0)).unwrap();
    for s in 1..=len {
        let last = s == len;
        buf.push(
            &[s as f32 / 10.0],
            s as f32,
            &obs(ep, s),
            last && terminated,
            last && !terminated,
        )
        .unwrap();
    }
}

fn gather_all(buf: &ReplayBuffer) -> SampleBuffers {
    let mut out = SampleBuffers::default();
    let positions: Vec<usize> = (0..buf.len()).collect();
    buf.gather_into(&positions, &mut out).unwrap();
    out
}

#[test]
fn stacks_repeat_the_first_frame_and_never_mix_episodes() {
    let mut buf = ReplayBuffer::new(&cfg(100, 0.1), layout()).unwrap();
    run_episode(&mut buf, 1, 4, false);
    run_episode(&mut buf, 2, 2, true);
    assert_eq!(buf.len(), 6);
    let out = gather_all(&buf);
    // Episode 1, step 0 -> 1.
    assert_eq!(stack_of(&out.obs_pixels, 0), vec![(1, 0), (1, 0), (1, 0)]);
    assert_eq!(stack_of(&out.next_pixels, 0), vec![(1, 0), (1, 0), (1, 1)]);
    assert_eq!(stack_of(&out.obs_pixels, 1), vec![(1, 0), (1, 0), (1, 1)]);
    assert_eq!(stack_of(&out.obs_pixels, 3), vec![(1, 1), (1, 2), (1, 3)]);
    assert_eq!(stack_of(&out.next_pixels, 3), vec![(1, 2), (1, 3), (1, 4)]);
    // Episode 2 starts fresh: no frame of episode 1 in its stacks.
    assert_eq!(stack_of(&out.obs_pixels, 4), vec![(2, 0), (2, 0), (2, 0)]);
    assert_eq!(stack_of(&out.next_pixels, 4), vec![(2, 0), (2, 0), (2, 1)]);
    assert_eq!(stack_of(&out.next_pixels, 5), vec![(2, 0), (2, 1), (2, 2)]);
}

#[test]
fn next_observation_action_reward_and_flags_align() {
    let mut buf = ReplayBuffer::new(&cfg(100, 0.1), layout()).unwrap();
    run_episode(&mut buf, 1, 3, false); // truncated at the end
    run_episode(&mut buf, 2, 2, true); // terminated at the end
    let out = gather_all(&buf);
    let expect = [
        (1, 1, false, false),
        (1, 2, false, false),
        (1, 3, false, true),
        (2, 1, false, false),
        (2, 2, true, false),
    ];
    for (i, &(ep, step, term, trunc)) in expect.iter().enumerate() {
        assert_eq!(
            out.obs_state[2 * i..2 * i + 2],
            [ep as f32, (step - 1) as f32]
        );
        assert_eq!(out.next_state[2 * i..2 * i + 2], [ep as f32, step as f32]);
        assert_eq!(out.action[i], step as f32 / 10.0);
        assert_eq!(out.reward[i], step as f32);
        assert_eq!(
            out.not_terminated[i],
            if term { 0.0 } else { 1.0 },
            "row {i}"
        );
        assert_eq!(out.truncated[i], if trunc { 1.0 } else { 0.0 }, "row {i}");
    }
}

#[test]
fn bytes_per_transition_at_100x100_is_at_most_35_kb() {
    let layout = ReplayLayout {
        frame: Some(PixelShape {
            channels: 3,
            height: 100,
            width: 100,
        }),
        state_dim: 0,
        action_dim: 6,
    };
    // Bytes scale linearly with capacity; 10k keeps the test's allocation small.
    let buf = ReplayBuffer::new(
        &ReplayConfig {
            capacity: 10_000,
            ..ReplayConfig::default()
        },
        layout,
    )
    .unwrap();
    let per = buf.allocated_bytes() as f64 / 10_000.0;
    assert!(per <= 35_000.0, "{per} bytes per transition");
    assert!(
        per >= 30_000.0,
        "{per} bytes per transition: a frame alone is 30 kB"
    );
}

/// Check every valid transition: stacks are consecutive frames of one episode
/// (first frame repeated), and the next stack is the obs stack shifted by one.
fn assert_all_stacks_consistent(buf: &ReplayBuffer) {
    let out = gather_all(buf);
    for i in 0..buf.len() {
        let o = stack_of(&out.obs_pixels, i);
        let n = stack_of(&out.next_pixels, i);
        let ep = o[2].0;
        assert!(
            o.iter().chain(n.iter()).all(|f| f.0 == ep),
            "mixed episodes at {i}: {o:?} {n:?}"
        );
        let last = o[2].1;
        for (a, f) in o.iter().enumerate() {
            assert_eq!(
                f.1,
                (last as i32 - 2 + a as i32).max(0) as u8,
                "obs stack {o:?}"
            );
        }
        assert_eq!(n[2].1, last + 1);
        assert_eq!(n[0].1, (last as i32 - 1).max(0) as u8);
        assert_eq!(out.obs_state[2 * i..2 * i + 2], [ep as f32, last as f32]);
    }
}

#[test]
fn ring_overwrite_keeps_every_stack_valid() {
    // Tiny ring, episodes of varying length, many wraps.
    for headroom in [0.0, 0.1, 0.5] {
        let mut buf = ReplayBuffer::new(&cfg(10, headroom), layout()).unwrap();
        for ep in 0..40u8 {
            run_episode(&mut buf, ep, 1 + ep % 5, ep % 3 == 0);
            assert!(buf.len() <= 10);
            assert_all_stacks_consistent(&buf);
        }
        assert!(
            buf.len() >= 5,
            "headroom {headroom}: only {} valid",
            buf.len()
        );
        // The newest transition is always valid: it is the last row.
        let out = gather_all(&buf);
        let last = buf.len() - 1;
        assert_eq!(stack_of(&out.next_pixels, last)[2], (39, 1 + 39 % 5));
    }
    // With headroom for the episode starts, the ring keeps exactly `capacity`.
    let mut buf = ReplayBuffer::new(&cfg(10, 0.5), layout()).unwrap();
    for ep in 0..10u8 {
        run_episode(&mut buf, ep, 5, false);
    }
    assert_eq!(buf.len(), 10);
}

#[test]
fn bad_inputs_are_errors() {
    let mut buf = ReplayBuffer::new(&cfg(10, 0.1), layout()).unwrap();
    assert!(matches!(
        buf.push(&[0.0], 0.0, &obs(0, 1), false, false),
        Err(SacError::Input(_))
    ));
    buf.start_episode(&obs(0, 0)).unwrap();
    assert!(matches!(
        buf.push(&[0.0, 1.0], 0.0, &obs(0, 1), false, false),
        Err(SacError::Input(_))
    ));
    let mut wrong = obs(0, 1);
    wrong.pixels = Some(vec![0; 3]);
    assert!(matches!(
        buf.push(&[0.0], 0.0, &wrong, false, false),
        Err(SacError::Input(_))
    ));
    let mut out = SampleBuffers::default();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert!(matches!(
        buf.sample_into(&mut rng, 4, &mut out),
        Err(SacError::NotEnoughData { .. })
    ));
    buf.push(&[0.0], 0.0, &obs(0, 1), false, true).unwrap();
    // Episode closed by truncation: the next push needs start_episode.
    assert!(buf.push(&[0.0], 0.0, &obs(0, 2), false, false).is_err());
    assert!(buf.gather_into(&[1], &mut out).is_err());
    assert!(ReplayBuffer::new(&cfg(0, 0.1), layout()).is_err());
}

#[test]
fn sampling_is_uniform_over_valid_transitions() {
    let mut buf = ReplayBuffer::new(&cfg(50, 0.1), layout()).unwrap();
    for ep in 0..10u8 {
        run_episode(&mut buf, ep, 10, false);
    }
    assert_eq!(buf.len(), 50);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut out = SampleBuffers::default();
    let mut counts = [0usize; 50];
    for _ in 0..200 {
        buf.sample_into(&mut rng, 128, &mut out).unwrap();
        for &p in &out.positions {
            counts[p] += 1;
        }
        // Only the last 5 episodes (5..10) survive in a 50-transition ring.
        assert!(out.obs_state.chunks(2).all(|s| s[0] >= 5.0));
    }
    let mean = 200.0 * 128.0 / 50.0;
    assert!(
        counts
            .iter()
            .all(|&c| (c as f64 - mean).abs() < 0.25 * mean),
        "{counts:?}"
    );
}

#[test]
fn save_load_round_trip_and_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.bin");
    let mut buf = ReplayBuffer::new(&cfg(20, 0.1), layout()).unwrap();
    for ep in 0..7u8 {
        run_episode(&mut buf, ep, 4, ep == 3);
    }
    buf.start_episode(&obs(9, 0)).unwrap();
    buf.save(&path).unwrap();
    let mut loaded = ReplayBuffer::load(&path).unwrap();
    assert_eq!(loaded.len(), buf.len());
    assert_eq!(loaded.config(), buf.config());
    let (a, b) = (gather_all(&buf), gather_all(&loaded));
    assert_eq!(a.obs_pixels, b.obs_pixels);
    assert_eq!(a.next_pixels, b.next_pixels);
    assert_eq!(a.obs_state, b.obs_state);
    assert_eq!(a.action, b.action);
    assert_eq!(a.reward, b.reward);
    assert_eq!(a.not_terminated, b.not_terminated);
    assert_eq!(a.truncated, b.truncated);
    // The open episode continues after loading.
    loaded.push(&[0.5], 1.0, &obs(9, 1), false, false).unwrap();
    let c = gather_all(&loaded);
    assert_eq!(
        stack_of(&c.next_pixels, loaded.len() - 1),
        vec![(9, 0), (9, 0), (9, 1)]
    );

    // Truncated file.
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.bin");
    std::fs::write(&cut, &bytes[..bytes.len() - 7]).unwrap();
    let err = ReplayBuffer::load(&cut).unwrap_err();
    assert!(matches!(err, SacError::BadFile { .. }), "{err}");
    assert!(err.to_string().contains("truncated"), "{err}");
    // Foreign file.
    let foreign = dir.path().join("foreign.bin");
    std::fs::write(&foreign, b"PK\x03\x04 definitely not a replay buffer").unwrap();
    let err = ReplayBuffer::load(&foreign).unwrap_err();
    assert!(err.to_string().contains("magic"), "{err}");
    // Future version.
    let mut v2 = bytes.clone();
    v2[8] = 2;
    let future = dir.path().join("v2.bin");
    std::fs::write(&future, &v2).unwrap();
    let err = ReplayBuffer::load(&future).unwrap_err();
    assert!(err.to_string().contains("version"), "{err}");
    // No temporary file is left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(
        names.iter().all(|n| !n.to_string_lossy().contains(".tmp")),
        "{names:?}"
    );
}

#[test]
fn per_position_reader_matches_gather() {
    let mut buf = ReplayBuffer::new(&cfg(8, 0.5), layout()).unwrap();
    for ep in 0..5u8 {
        run_episode(&mut buf, ep, 3, false);
    }
    let out = gather_all(&buf);
    assert_eq!(buf.positions(), 0..buf.len());
    let mut stack = vec![0u8; buf.stacked_shape().unwrap().len()];
    for p in buf.positions() {
        buf.obs_stack_into(p, &mut stack).unwrap();
        assert_eq!(stack, out.obs_pixels[p * 6..(p + 1) * 6]);
        assert_eq!(buf.action(p).unwrap(), &out.action[p..p + 1]);
        let same_episode = out.obs_state[2 * p] == out.obs_state[2 * buf.positions().start];
        assert_eq!(
            buf.episode_id(p).unwrap() == buf.episode_id(0).unwrap(),
            same_episode
        );
    }
    assert!(buf.episode_id(buf.len()).is_err());
    assert!(buf.obs_stack_into(0, &mut [0u8; 5]).is_err());
}

/// The 16 header words of a replay file after the magic bytes, for
/// hand-made hostile files.
fn hostile_file(dir: &std::path::Path, words: [u64; 16]) -> std::path::PathBuf {
    let p = dir.join("hostile.bin");
    let mut bytes = rlatte_sac::replay::REPLAY_MAGIC.to_vec();
    for w in words {
        bytes.extend_from_slice(&w.to_le_bytes());
    }
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn a_header_claiming_a_huge_ring_is_an_error_not_an_abort() {
    let dir = tempfile::tempdir().unwrap();
    let v = rlatte_sac::replay::REPLAY_FORMAT_VERSION;
    let headroom = 0.1f64.to_bits();
    // 2^33 frame slots of 4096x4096x3 and nothing stored: 136 bytes that once
    // asked the allocator for ~4e17 bytes and aborted the process
    let cap = 1u64 << 32;
    let ring = cap + (cap as f64 * 0.1).ceil() as u64;
    let cases: [[u64; 16]; 4] = [
        [
            v,
            cap,
            3,
            1 << 33,
            1,
            3,
            4096,
            4096,
            0,
            1,
            0,
            0,
            0,
            0,
            0,
            headroom,
        ],
        // frame dims whose product wraps around u64
        [
            v,
            10,
            3,
            14,
            1,
            1 << 32,
            1 << 32,
            1 << 32,
            0,
            1,
            0,
            0,
            0,
            0,
            0,
            headroom,
        ],
        // a frame stack far beyond any real one (each sampled stack is
        // rebuilt in memory: 1000 frames per transition)
        [v, 10, 1000, 1011, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0, headroom],
        // a headroom so large that the ring size overflows u64
        [
            v,
            10,
            3,
            14,
            0,
            0,
            0,
            0,
            1,
            1,
            0,
            0,
            0,
            0,
            0,
            1e300f64.to_bits(),
        ],
    ];
    // A ring consistent with the config, far beyond memory, and nothing
    // stored: a valid empty buffer that holds no memory until written to.
    let p = hostile_file(
        dir.path(),
        [
            v, cap, 3, ring, 1, 3, 4096, 4096, 0, 1, 0, 0, 0, 0, 0, headroom,
        ],
    );
    let empty = ReplayBuffer::load(&p).unwrap();
    assert!(empty.is_empty());
    assert_eq!(empty.allocated_bytes(), 0);
    for words in cases {
        let p = hostile_file(dir.path(), words);
        assert_eq!(std::fs::metadata(&p).unwrap().len(), 136);
        let err = ReplayBuffer::load(&p).unwrap_err().to_string();
        assert!(err.contains("hostile.bin"), "{err}");
        assert!(
            err.contains("inconsistent") || err.contains("cannot hold"),
            "{words:?}: {err}"
        );
    }
}

/// Everything a caller may do with a loaded buffer: read every transition,
/// sample, then keep filling it. None of it may panic.
fn exercise(buf: &mut ReplayBuffer) {
    let out = gather_all(buf);
    assert_eq!(out.batch, buf.len());
    if let Some(shape) = buf.stacked_shape() {
        let mut stack = vec![0u8; shape.len()];
        for p in buf.positions() {
            buf.obs_stack_into(p, &mut stack).unwrap();
            buf.action(p).unwrap();
            buf.ended(p).unwrap();
            buf.episode_id(p).unwrap();
        }
    }
    if !buf.is_empty() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        buf.sample_into(&mut rng, 8, &mut SampleBuffers::default())
            .unwrap();
    }
    // The layout may have been corrupted into another consistent one: then
    // these are shape errors, never panics.
    if buf.start_episode(&obs(40, 0)).is_ok() {
        for s in 1..4 {
            let _ = buf.push(&[0.5], 1.0, &obs(40, s), false, s == 3);
        }
        gather_all(buf);
    }
}

/// Every truncation of a replay file (so every section boundary), huge and
/// odd values in each header word, and 2048 random 1-3 byte corruptions:
/// each is a `BadFile` error naming the file, or a buffer that holds no more
/// memory than the file's data and that every reader and writer handles.
#[test]
fn truncated_corrupted_and_huge_replay_files_are_errors_not_panics() {
    use proptest::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("replay.bin");
    let mut buf = ReplayBuffer::new(&cfg(20, 0.1), layout()).unwrap();
    for ep in 0..7u8 {
        run_episode(&mut buf, ep, 4, ep == 3);
    }
    buf.start_episode(&obs(9, 0)).unwrap();
    buf.save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let n = bytes.len();
    let path = dir.path().join("mutant.bin");
    let named = |e: &SacError| e.to_string().contains("mutant.bin");
    let load = |b: &[u8]| {
        // a new file each time: ext4 flushes a truncated-and-rewritten one on close
        let _ = std::fs::remove_file(&path);
        std::fs::write(&path, b).unwrap();
        ReplayBuffer::load(&path)
    };

    for cut in 0..n {
        let e = load(&bytes[..cut]).unwrap_err();
        assert!(
            matches!(e, SacError::BadFile { .. }) && named(&e),
            "{cut}: {e}"
        );
    }
    let mut words = 0;
    for w in 0..16 {
        let at = 8 + 8 * w;
        let old = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
        for v in [
            0,
            1,
            old.wrapping_add(1),
            old.wrapping_sub(1),
            1 << 32,
            1 << 33,
            1 << 62,
            u64::MAX,
        ] {
            let mut b = bytes.clone();
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            match load(&b) {
                Ok(mut loaded) => {
                    assert!(loaded.allocated_bytes() <= n, "word {w} = {v}");
                    exercise(&mut loaded);
                }
                Err(e) => assert!(named(&e), "{e}"),
            }
            words += 1;
        }
    }

    let loaded = std::cell::Cell::new(0usize);
    let tried = rlatte_testkit::corrupted_copies(&bytes, 2048, |b| {
        match load(b) {
            Ok(mut buf) => {
                loaded.set(loaded.get() + 1);
                prop_assert!(buf.allocated_bytes() <= n);
                exercise(&mut buf);
            }
            Err(e) => prop_assert!(named(&e), "{}", e),
        }
        Ok(())
    });
    println!(
        "replay.bin ({n} bytes): {n} truncations, {words} header values, {} corrupted copies ({} still loadable)",
        tried,
        loaded.get()
    );
    assert!(n > 500);
    assert_eq!(words, 128);
    assert_eq!(tried, 2048);
}
