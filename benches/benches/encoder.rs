//! Benchmarks of the encoders of rlatte-encoder at 84×84 with 3 stacked frames:
//! forward at batch 1 (acting) and forward + backward at batch 128 (an update),
//! for the `pixel` (SAC-AE/RAD, 32 filters) and the full `rlatte` encoder.
//! Names are fixed so results compare over time: `encoder/pixel_fwd_b1`,
//! `encoder/rlatte_fwd_b1`, `encoder/pixel_fwd_bwd_b128`,
//! `encoder/rlatte_fwd_bwd_b128`.
//!
//! Run: `cargo bench -p rlatte-benches --bench encoder`. σ is set to 0.5 for
//! R-LAtte so that the attention path's backward is not trivially zero.

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use rlatte_nn::kernels::Compute;
use std::hint::black_box;
use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, Criterion, SamplingMode};
use rlatte_encoder::{Encoder, EncoderConfig, PixelEncoderConfig, PixelShape};
use rlatte_nn::ParamGroup;

fn observation(batch: usize, shape: PixelShape) -> Tensor {
    let n = batch * shape.channels * shape.height * shape.width;
    let v: Vec<f32> = (0..n as u64)
        .map(|i| (((i * 1_103_515_245 + 12_345) >> 8) % 256) as f32)
        .collect();
    Tensor::from_vec(
        v,
        (batch, shape.channels, shape.height, shape.width),
        &Device::Cpu,
    )
    .expect("observation")
}

fn build(cfg: &EncoderConfig, shape: PixelShape) -> (ParamGroup, Encoder) {
    let group = ParamGroup::new(0, &Device::Cpu);
    let enc = Encoder::new(cfg, shape, Compute::F32, group.vb()).expect("encoder");
    if let Some(s) = group.get("trunk.sigma") {
        s.set(&(s.ones_like().expect("ones") * 0.5).expect("scale"))
            .expect("set sigma");
    }
    (group, enc)
}

fn bench_encoders(c: &mut Criterion) {
    let shape = PixelShape::frames(3, 84, 84);
    let mut g = c.benchmark_group("encoder");
    g.sample_size(10);
    g.warm_up_time(Duration::from_secs(1));
    let cases = [
        ("pixel", EncoderConfig::Pixel(PixelEncoderConfig::default())),
        ("rlatte", EncoderConfig::default()),
    ];
    let x1 = observation(1, shape);
    let x128 = observation(128, shape);
    for (name, cfg) in &cases {
        let (_group, enc) = build(cfg, shape);
        g.bench_function(format!("{name}_fwd_b1"), |b| {
            b.iter(|| black_box(enc.forward(black_box(&x1)).expect("forward")))
        });
    }
    // One b128 update takes on the order of a second: flat sampling keeps the
    // run at about sample_size iterations.
    g.sampling_mode(SamplingMode::Flat);
    g.measurement_time(Duration::from_secs(10));
    for (name, cfg) in &cases {
        let (_group, enc) = build(cfg, shape);
        g.bench_function(format!("{name}_fwd_bwd_b128"), |b| {
            b.iter(|| {
                let loss = enc
                    .forward(black_box(&x128))
                    .expect("forward")
                    .sum_all()
                    .expect("sum");
                black_box(loss.backward().expect("backward"))
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_encoders);
fn main() {
    // as the `rlatte` CLI does; RLATTE_DEFAULT_MALLOC=1 keeps glibc's defaults (A/B)
    if std::env::var_os("RLATTE_DEFAULT_MALLOC").is_none() {
        rlatte_nn::allocator::keep_freed_memory();
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
