//! Benchmarks of the replay buffer and augmentations: `replay/sample_b128`
//! (a batch of 128 stacked 84×84 frame pairs rebuilt from the ring),
//! `augment/crop_b128` (RAD crop 100→84 of 128 9-channel stacks) and
//! `augment/shift_b128` (DrQ shift, pad 4, of 128 9×84×84 stacks).

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rlatte_envs::{Observation, PixelShape};
use rlatte_sac::{
    Augmentation, BatchShape, ReplayBuffer, ReplayConfig, ReplayLayout, SampleBuffers,
};

fn filled_replay(side: usize, transitions: usize) -> ReplayBuffer {
    let layout = ReplayLayout {
        frame: Some(PixelShape {
            channels: 3,
            height: side,
            width: side,
        }),
        state_dim: 0,
        action_dim: 6,
    };
    let cfg = ReplayConfig {
        capacity: transitions,
        ..ReplayConfig::default()
    };
    let mut buf = ReplayBuffer::new(&cfg, layout).expect("replay");
    let mut rng = StdRng::seed_from_u64(0);
    let frame = |rng: &mut StdRng| Observation {
        state: vec![],
        pixels: Some((0..3 * side * side).map(|_| rng.gen()).collect()),
    };
    let mut t = 0;
    while t < transitions {
        buf.start_episode(&frame(&mut rng)).expect("start");
        for s in 0..125 {
            let last = s == 124 || t + 1 == transitions;
            buf.push(&[0.1; 6], 1.0, &frame(&mut rng), false, last)
                .expect("push");
            t += 1;
            if last {
                break;
            }
        }
    }
    buf
}

fn bench_sample(c: &mut Criterion) {
    let buf = filled_replay(84, 5000);
    let mut out = SampleBuffers::default();
    let mut rng = StdRng::seed_from_u64(1);
    c.bench_function("replay/sample_b128", |b| {
        b.iter(|| buf.sample_into(&mut rng, 128, &mut out).expect("sample"))
    });
}

fn bench_augment(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(2);
    let s100 = BatchShape::new(
        128,
        PixelShape {
            channels: 9,
            height: 100,
            width: 100,
        },
    );
    let src100: Vec<u8> = (0..s100.len()).map(|i| (i % 251) as u8).collect();
    let mut dst = Vec::new();
    c.bench_function("augment/crop_b128", |b| {
        b.iter(|| {
            Augmentation::Crop { size: 84 }
                .apply_train(&src100, s100, &mut rng, &mut dst)
                .expect("crop")
        })
    });
    let s84 = BatchShape::new(
        128,
        PixelShape {
            channels: 9,
            height: 84,
            width: 84,
        },
    );
    let src84: Vec<u8> = (0..s84.len()).map(|i| (i % 251) as u8).collect();
    c.bench_function("augment/shift_b128", |b| {
        b.iter(|| {
            Augmentation::Shift { pad: 4 }
                .apply_train(&src84, s84, &mut rng, &mut dst)
                .expect("shift")
        })
    });
}

criterion_group!(benches, bench_sample, bench_augment);
criterion_main!(benches);
