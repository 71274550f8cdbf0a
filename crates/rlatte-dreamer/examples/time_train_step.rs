//! Time Dreamer training steps at the DMC defaults (64×64 frames, a
//! 6-dimensional action as walker's) on a synthetic replay: wall-clock and
//! process CPU time per step, the CPU time being what matters on a machine
//! shared with other jobs. For profiling (`perf record`) and for quick
//! before/after comparisons; the criterion bench `dreamer/train_step` is the
//! reference measurement.
//!
//! `RAYON_NUM_THREADS=1 DREAMER_B=50 DREAMER_T=50 DREAMER_STEPS=3 \
//!  cargo run --release -p rlatte-dreamer --example time_train_step`
//! (batch `DREAMER_B` sequences of `DREAMER_T` observations; the defaults
//! are 50, 50 and 3). The first step includes warming the allocator.

use std::time::Instant;

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_dreamer::{DreamerAgent, DreamerConfig, Episode, EpisodeReplay};

const ACTION_DIM: usize = 6;
const FRAME: usize = 3 * 64 * 64;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    rlatte_nn::allocator::keep_freed_memory();
    let (b, t) = (env("DREAMER_B", 50), env("DREAMER_T", 50));
    let steps = env("DREAMER_STEPS", 3);
    let mut replay = EpisodeReplay::new(FRAME, ACTION_DIM)?;
    for e in 0..2u64 {
        let n = 501;
        replay.add(Episode {
            frames: (0..n * FRAME)
                .map(|i| ((i as u64).wrapping_mul(2654435761).wrapping_add(e) >> 7) as u8)
                .collect(),
            actions: (0..n * ACTION_DIM)
                .map(|i| ((i % 7) as f32 - 3.0) / 3.0)
                .collect(),
            rewards: (0..n).map(|i| (i % 5) as f32 / 5.0).collect(),
        })?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = replay.sample(b, t, &mut rng)?;
    let mut agent = DreamerAgent::new(&DreamerConfig::default(), ACTION_DIM, 0, &Device::Cpu)?;
    println!(
        "batch {b} x {t}, RAYON_NUM_THREADS={}",
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into())
    );
    for i in 0..steps {
        let (wall, cpu) = (Instant::now(), rlatte_testkit::process_cpu_seconds());
        agent.train_step(&batch, &mut rng)?;
        println!(
            "step {i}: {:.2} s wall, {:.2} s cpu",
            wall.elapsed().as_secs_f64(),
            rlatte_testkit::process_cpu_seconds() - cpu
        );
    }
    Ok(())
}
