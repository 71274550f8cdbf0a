//! Dreamer benchmarks on the CPU, at the DMC defaults (64×64 frames, model
//! state 30 + 200, heads of 400 units, a 6-dimensional action as walker's):
//! `dreamer/train_step`, one full training step on 50 sequences of 50
//! observations (world-model loss over 2,500 frames, imagination of 15 steps
//! from each of the 2,500 posterior states, actor and value losses, three
//! backward passes, three clipped Adam steps), and `dreamer/act_b1`, one
//! exploring action (encoder, one posterior step, one actor sample).
//!
//! Run: `cargo bench -p rlatte-benches --bench dreamer` (see docs/benchmarks.md).

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use std::hint::black_box;
use std::time::Duration;

use candle_core::Device;
use criterion::{criterion_group, Criterion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_dreamer::{DreamerAgent, DreamerConfig, Episode, EpisodeReplay};

const ACTION_DIM: usize = 6;
const FRAME: usize = 3 * 64 * 64;

fn replay() -> EpisodeReplay {
    let mut r = EpisodeReplay::new(FRAME, ACTION_DIM).expect("replay");
    for e in 0..2u64 {
        let n = 501;
        r.add(Episode {
            frames: (0..n * FRAME)
                .map(|i| ((i as u64).wrapping_mul(2654435761).wrapping_add(e) >> 7) as u8)
                .collect(),
            actions: (0..n * ACTION_DIM)
                .map(|i| ((i % 7) as f32 - 3.0) / 3.0)
                .collect(),
            rewards: (0..n).map(|i| (i % 5) as f32 / 5.0).collect(),
        })
        .expect("episode");
    }
    r
}

fn bench_train_step(c: &mut Criterion) {
    let mut g = c.benchmark_group("dreamer");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(30));
    let replay = replay();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = replay.sample(50, 50, &mut rng).expect("batch");
    let mut agent =
        DreamerAgent::new(&DreamerConfig::default(), ACTION_DIM, 0, &Device::Cpu).expect("agent");
    g.bench_function("train_step", |b| {
        b.iter(|| black_box(agent.train_step(&batch, &mut rng).expect("train step")))
    });
    let frame = &batch.frames[..FRAME];
    g.sample_size(30).measurement_time(Duration::from_secs(3));
    g.bench_function("act_b1", |b| {
        let mut state = None;
        b.iter(|| black_box(agent.act(frame, &mut state, true, &mut rng).expect("act")))
    });
    g.finish();
}

criterion_group!(benches, bench_train_step);
fn main() {
    if std::env::var_os("RLATTE_DEFAULT_MALLOC").is_none() {
        rlatte_nn::allocator::keep_freed_memory();
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
