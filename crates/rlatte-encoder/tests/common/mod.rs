//! What the PyTorch fixtures are made from, shared by the exporter example
//! (`examples/export_fixture_weights.rs`) and the fixture test: the encoder
//! configurations, their seeds, the deterministic parameter perturbation, and
//! the input formulas (regenerated here and in `scripts/make_encoder_fixtures.py`
//! instead of being stored). Also a seeded `randn` for the behaviour tests
//! (`encoders.rs`), in place of candle's unseeded `Tensor::randn`.
#![allow(dead_code)]

use candle_core::{DType, Device, FloatDType, Shape, Tensor};
use rlatte_encoder::{
    Encoder, EncoderConfig, PixelEncoderConfig, PixelShape, RLatteConfig, Variant,
};
use rlatte_nn::kernels::Compute;
use rlatte_nn::ParamGroup;

/// Batch size of the fixture inputs.
pub const BATCH: usize = 2;
/// Observation shape of the fixtures: 3 frames, 84×84.
pub fn obs_shape() -> PixelShape {
    PixelShape::frames(3, 84, 84)
}

/// `(fixture name, config, seed)` of every encoder in the fixture file.
///
/// The fixtures were made with the SAC-AE head (tanh after the LayerNorm,
/// `head(tanh=True)` in the script), so every case turns tanh on; the RAD head
/// (the default, no tanh) is the same up to that tanh, which `fixtures.rs`
/// checks too.
pub fn cases() -> Vec<(String, EncoderConfig, u64)> {
    let mut v = vec![(
        "pixel".to_string(),
        EncoderConfig::Pixel(PixelEncoderConfig {
            tanh: true,
            ..Default::default()
        }),
        100,
    )];
    for (i, variant) in Variant::ALL.into_iter().enumerate() {
        v.push((
            format!("rlatte-{variant}"),
            EncoderConfig::RLatte(RLatteConfig {
                variant,
                tanh: true,
                ..Default::default()
            }),
            200 + i as u64,
        ));
    }
    v
}

/// Build the encoder of a case and move biases, LayerNorm parameters and σ off
/// their constant init with fixed formulas, so the fixtures exercise them.
pub fn build(cfg: &EncoderConfig, seed: u64) -> (ParamGroup, Encoder) {
    let g = ParamGroup::new(seed, &Device::Cpu);
    let enc = Encoder::new(cfg, obs_shape(), Compute::F32, g.vb()).unwrap();
    for (name, var) in g.named_vars() {
        let n = var.elem_count();
        let vals: Option<Vec<f32>> = if name.ends_with("sigma") {
            Some((0..n).map(|c| 0.2 + 0.6 * (c as f32 / n as f32)).collect())
        } else if name.ends_with("bias") {
            Some((0..n).map(|c| 0.05 * ((c as f32) * 0.7).sin()).collect())
        } else if name.ends_with("ln.weight") {
            Some(
                (0..n)
                    .map(|c| 1.0 + 0.1 * ((c as f32) * 0.3).cos())
                    .collect(),
            )
        } else {
            None
        };
        if let Some(vals) = vals {
            var.set(&Tensor::from_vec(vals, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    (g, enc)
}

/// Observations `[B, 9, 84, 84]` with `obs[i] = ((i·1103515245 + 12345) >> 8) mod 256`
/// over the flat index `i` (u8 values as f32).
pub fn observation() -> Tensor {
    let s = obs_shape();
    let n = BATCH * s.channels * s.height * s.width;
    let v: Vec<f32> = (0..n as u64)
        .map(|i| (((i * 1_103_515_245 + 12_345) >> 8) % 256) as f32)
        .collect();
    Tensor::from_vec(v, (BATCH, s.channels, s.height, s.width), &Device::Cpu).unwrap()
}

/// Action dimension of the policy fixture.
pub const ACTION_DIM: usize = 6;

/// Policy inputs `(μ, raw log σ, ε)`, each `[B, A]`, from flat index `i`:
/// `μ = 0.8 sin(0.37 i)`, `raw = 1.5 cos(0.23 i)`, `ε = 1.2 sin(1.7 i + 0.3)`.
pub fn policy_inputs() -> (Tensor, Tensor, Tensor) {
    let n = BATCH * ACTION_DIM;
    let f = |g: &dyn Fn(f64) -> f64| {
        let v: Vec<f32> = (0..n).map(|i| g(i as f64) as f32).collect();
        Tensor::from_vec(v, (BATCH, ACTION_DIM), &Device::Cpu).unwrap()
    };
    (
        f(&|i| 0.8 * (0.37 * i).sin()),
        f(&|i| 1.5 * (0.23 * i).cos()),
        f(&|i| 1.2 * (1.7 * i + 0.3).sin()),
    )
}

/// f32 values of a tensor, flattened.
pub fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

/// Seeded stand-in for candle's unseeded `Tensor::randn(mean, std, shape, dev)`:
/// i.i.d. normal values of dtype `T` with that mean and standard deviation,
/// drawn by rlatte-nn's seeded `ParamGroup` initialisation (a ChaCha8 stream
/// derived from `seed`), detached, and the same for the same arguments.
pub fn randn<T: FloatDType, S: Into<Shape>>(
    seed: u64,
    mean: T,
    std: T,
    shape: S,
    dev: &Device,
) -> Tensor {
    let init = candle_nn::Init::Randn {
        mean: mean.to_f64(),
        stdev: std.to_f64(),
    };
    ParamGroup::with_dtype(seed, T::DTYPE, dev)
        .vb()
        .get_with_hints(shape, "randn", init)
        .expect("seeded test tensor")
        .detach()
}
