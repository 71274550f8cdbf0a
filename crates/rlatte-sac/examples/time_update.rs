//! Time SAC updates on a synthetic batch (128 frames of 84×84 with 3 stacked
//! RGB frames, a 6-dimensional action as walker's): wall-clock and process
//! CPU time per update, the CPU time being what matters on a machine shared
//! with other jobs. For profiling (`perf record`) and quick before/after
//! comparisons; the criterion bench `sac_update/*_b128` is the reference
//! measurement.
//!
//! `RAYON_NUM_THREADS=1 SAC_ENCODER=rlatte SAC_UPDATES=10 \
//!  cargo run --release -p rlatte-sac --example time_update`
//! (`SAC_ENCODER` is `rlatte` or `pixel`; updates run in pairs, one with and
//! one without the actor step, as in the bench; the first pair warms the
//! allocator and is reported on its own). `RLATTE_CPU_ISA` caps the
//! kernels' instruction set as everywhere.

use std::time::Instant;

use candle_core::{Device, Tensor};
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig};
use rlatte_envs::PixelShape;
use rlatte_sac::{
    AgentObsSpec, Batch, ObservationConfig, PixelObservationConfig, SacAgent, SacConfig,
};

const BATCH: usize = 128;
const ACTION_DIM: usize = 6;
const SHAPE: PixelShape = PixelShape {
    channels: 9,
    height: 84,
    width: 84,
};

fn pixels(n: usize, seed: u64) -> Vec<u8> {
    (0..n)
        .map(|i| ((i as u64).wrapping_mul(2654435761).wrapping_add(seed) >> 7) as u8)
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // as the CLI and the benches do: reuse freed tensor buffers
    rlatte_nn::allocator::keep_freed_memory();
    let encoder = match std::env::var("SAC_ENCODER").as_deref() {
        Ok("pixel") => EncoderConfig::Pixel(PixelEncoderConfig::default()),
        Ok("rlatte") | Err(_) => EncoderConfig::default(),
        Ok(other) => return Err(format!("SAC_ENCODER must be rlatte or pixel, not {other}").into()),
    };
    let pairs: usize = match std::env::var("SAC_UPDATES") {
        Ok(v) => v.parse::<usize>()?.div_ceil(2).max(1),
        Err(_) => 5,
    };
    let cfg = SacConfig {
        observation: ObservationConfig::Pixels(PixelObservationConfig {
            encoder,
            ..Default::default()
        }),
        ..Default::default()
    };
    let dev = Device::Cpu;
    let mut agent = SacAgent::new(&cfg, AgentObsSpec::Pixels(SHAPE), ACTION_DIM, 0, &dev)?;
    let n = BATCH * SHAPE.channels * SHAPE.height * SHAPE.width;
    let shape = (BATCH, SHAPE.channels, SHAPE.height, SHAPE.width);
    let batch = Batch {
        obs: Tensor::from_vec(pixels(n, 1), shape, &dev)?,
        next_obs: Tensor::from_vec(pixels(n, 2), shape, &dev)?,
        action: Tensor::rand(-1f32, 1.0, (BATCH, ACTION_DIM), &dev)?,
        reward: Tensor::rand(0f32, 1.0, (BATCH, 1), &dev)?,
        not_terminated: Tensor::ones((BATCH, 1), candle_core::DType::F32, &dev)?,
        obs_extra: Vec::new(),
        next_obs_extra: Vec::new(),
    };
    println!(
        "kernels: {:?}, threads: {}",
        rlatte_nn::kernels::kernels_in_use(cfg.compute),
        rayon::current_num_threads()
    );
    let (mut wall, mut cpu) = (0.0, 0.0);
    for pair in 0..=pairs {
        let (t0, c0) = (Instant::now(), rlatte_testkit::process_cpu_seconds());
        agent.update(&batch)?;
        agent.update(&batch)?;
        let (w, c) = (
            t0.elapsed().as_secs_f64() / 2.0,
            (rlatte_testkit::process_cpu_seconds() - c0) / 2.0,
        );
        if pair == 0 {
            println!("warm-up pair: {w:.3} s wall, {c:.3} CPU-s per update");
        } else {
            wall += w;
            cpu += c;
        }
    }
    println!(
        "{} updates: {:.3} s wall, {:.3} CPU-s per update",
        2 * pairs,
        wall / pairs as f64,
        cpu / pairs as f64
    );
    Ok(())
}
