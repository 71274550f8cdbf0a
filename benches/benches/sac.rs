//! End-to-end SAC benchmarks on the CPU: one full update at batch 128 (critic
//! step with the target computation; actor and α step every second update,
//! amortised over two updates; Polyak target updates) and one deterministic
//! action at batch 1, for the R-LAtte and the pixel encoder, 84×84, 3 frames;
//! and DrQ's update (`drq_b128`: `SacConfig::drq()`, the pixel encoder with
//! K = 2 target and M = 2 critic copies, so two observation and two
//! next-observation copies per batch; the augmentation itself is not timed,
//! as in the other update benches).
//!
//! Run: `cargo bench -p rlatte-benches --bench sac`; compare side by side with
//! `scripts/bench_torch.py --sac --no-conv` (see docs/benchmarks.md).
//! `RLATTE_CPU_ISA=avx2` runs the AVX2 kernels on an AVX-512 machine; the
//! level and kernels in use are printed first, and a bad value stops it.

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use std::hint::black_box;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use criterion::{criterion_group, Criterion};
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig};
use rlatte_envs::PixelShape;
use rlatte_nn::kernels::{Compute, Kernels};
use rlatte_sac::{
    AgentObsSpec, Batch, ObsRef, ObservationConfig, PixelObservationConfig, SacAgent, SacConfig,
};

const BATCH: usize = 128;
const ACTION_DIM: usize = 6; // walker
const SHAPE: PixelShape = PixelShape {
    channels: 9,
    height: 84,
    width: 84,
};

fn agent(encoder: EncoderConfig, compute: Compute) -> SacAgent {
    let cfg = SacConfig {
        observation: ObservationConfig::Pixels(PixelObservationConfig {
            encoder,
            ..Default::default()
        }),
        compute,
        ..Default::default()
    };
    SacAgent::new(
        &cfg,
        AgentObsSpec::Pixels(SHAPE),
        ACTION_DIM,
        0,
        &Device::Cpu,
    )
    .expect("agent")
}

fn pixels(n: usize, seed: u64) -> Vec<u8> {
    // a cheap deterministic byte pattern with some structure
    (0..n)
        .map(|i| ((i as u64).wrapping_mul(2654435761).wrapping_add(seed) >> 7) as u8)
        .collect()
}

/// A batch with `extra_obs` further observation copies and `extra_next`
/// further next-observation copies (DrQ's M − 1 and K − 1), each its own
/// pixels.
fn batch_with_copies(extra_obs: usize, extra_next: usize) -> Batch {
    let dev = Device::Cpu;
    let n = BATCH * SHAPE.channels * SHAPE.height * SHAPE.width;
    let shape = (BATCH, SHAPE.channels, SHAPE.height, SHAPE.width);
    // raw u8 pixels, as `SacAgent::make_batch` gives them to the update
    let px = |seed: u64| Tensor::from_vec(pixels(n, seed), shape, &dev).unwrap();
    Batch {
        obs_extra: (0..extra_obs as u64).map(|i| px(10 + i)).collect(),
        next_obs_extra: (0..extra_next as u64).map(|i| px(20 + i)).collect(),
        ..batch()
    }
}

fn batch() -> Batch {
    let dev = Device::Cpu;
    let n = BATCH * SHAPE.channels * SHAPE.height * SHAPE.width;
    let shape = (BATCH, SHAPE.channels, SHAPE.height, SHAPE.width);
    // raw u8 pixels, as `SacAgent::make_batch` gives them to the update
    let obs = Tensor::from_vec(pixels(n, 1), shape, &dev).unwrap();
    let next_obs = Tensor::from_vec(pixels(n, 2), shape, &dev).unwrap();
    Batch {
        obs,
        next_obs,
        action: Tensor::rand(-1f32, 1.0, (BATCH, ACTION_DIM), &dev).unwrap(),
        reward: Tensor::rand(0f32, 1.0, (BATCH, 1), &dev).unwrap(),
        not_terminated: Tensor::ones((BATCH, 1), candle_core::DType::F32, &dev).unwrap(),
        obs_extra: Vec::new(),
        next_obs_extra: Vec::new(),
    }
}

fn encoders() -> [(&'static str, EncoderConfig); 2] {
    [
        ("rlatte", EncoderConfig::default()),
        ("pixel", EncoderConfig::Pixel(PixelEncoderConfig::default())),
    ]
}

fn bench_update(c: &mut Criterion) {
    let mut g = c.benchmark_group("sac_update");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(20));
    let b = batch();
    // `<enc>_b128`: every fast fp32 kernel; `<enc>_b128_winograd`: the 3×3
    // stride-1 convs as Winograd instead of the direct kernels;
    // `<enc>_b128_im2col`: the direct conv kernels off (im2col + sgemm for
    // every conv); `<enc>_b128_bf16`: the experimental bf16 AMX convs. A/B
    // in one run.
    let variants = encoders().into_iter().flat_map(|(name, enc)| {
        [
            (name, enc, Compute::F32, ""),
            (
                name,
                enc,
                Compute::F32.with_kernels(Kernels::Winograd),
                "_winograd",
            ),
            (
                name,
                enc,
                Compute::F32.with_kernels(Kernels::Im2col),
                "_im2col",
            ),
            (name, enc, Compute::BF16, "_bf16"),
        ]
    });
    for (name, enc, compute, suffix) in variants {
        let mut a = agent(enc, compute);
        bench_updates(&mut g, &format!("{name}_b{BATCH}{suffix}"), &mut a, &b);
    }
    // DrQ: every fast fp32 kernel, as `pixel_b128`, with K = M = 2 copies.
    let drq = SacConfig::drq();
    let mut a = SacAgent::new(
        &drq,
        AgentObsSpec::Pixels(SHAPE),
        ACTION_DIM,
        0,
        &Device::Cpu,
    )
    .expect("DrQ agent");
    let b = batch_with_copies(drq.copies.critic - 1, drq.copies.target - 1);
    bench_updates(&mut g, &format!("drq_b{BATCH}"), &mut a, &b);
    g.finish();
}

/// Time `a.update(b)`: two updates per iteration (one with, one without the
/// actor step), reported per update.
fn bench_updates(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    a: &mut SacAgent,
    b: &Batch,
) {
    g.bench_function(name, |bch| {
        bch.iter_custom(|iters| {
            let start = Instant::now();
            for _ in 0..iters {
                black_box(a.update(b).unwrap());
                black_box(a.update(b).unwrap());
            }
            start.elapsed() / 2
        })
    });
}

fn bench_act(c: &mut Criterion) {
    let mut g = c.benchmark_group("act");
    g.sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    let px = pixels(SHAPE.channels * SHAPE.height * SHAPE.width, 3);
    for (name, enc) in encoders() {
        let mut a = agent(enc, Compute::F32);
        g.bench_function(format!("{name}_b1"), |bch| {
            bch.iter(|| black_box(a.act(ObsRef::Pixels(&px), true).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_act, bench_update);
fn main() {
    if let Err(e) = rlatte_nn::kernels::cpu_isa_env_cap() {
        eprintln!("{e}");
        std::process::exit(2);
    }
    eprintln!(
        "instruction set: {} (detected {}), convs: {}",
        rlatte_nn::kernels::cpu_isa(),
        rlatte_nn::kernels::detected_cpu_isa(),
        rlatte_nn::kernels::kernels_in_use(Compute::F32).isa
    );
    // as the `rlatte` CLI does; RLATTE_DEFAULT_MALLOC=1 keeps glibc's defaults (A/B)
    if std::env::var_os("RLATTE_DEFAULT_MALLOC").is_none() {
        rlatte_nn::allocator::keep_freed_memory();
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
