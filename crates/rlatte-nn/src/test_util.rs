//! Seeded random tensors for the tests: stand-ins for candle's
//! `Tensor::randn` / `Tensor::rand`, which draw from an unseeded thread RNG on
//! the CPU (an unlucky draw once failed a gradient check in CI).
//!
//! Compiled only for the unit tests (`#[cfg(test)]` in `lib.rs`) and, through
//! `tests/common/mod.rs`, for the integration tests; never part of the library.

use candle_core::{Device, FloatDType, Shape, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// `Tensor::randn(mean, std, shape, dev)` drawn from
/// `ChaCha8Rng::seed_from_u64(seed)`: i.i.d. normal values with that mean and
/// standard deviation, dtype `T`, the same for the same arguments.
pub fn randn<T: FloatDType, S: Into<Shape>>(
    seed: u64,
    mean: T,
    std: T,
    shape: S,
    dev: &Device,
) -> Tensor {
    let shape = shape.into();
    let (mean, std) = (mean.to_f64(), std.to_f64());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f64> = (0..shape.elem_count())
        .map(|_| {
            let z: f64 = StandardNormal.sample(&mut rng);
            mean + std * z
        })
        .collect();
    from_f64(v, shape, T::DTYPE, dev)
}

/// `Tensor::rand(lo, up, shape, dev)` drawn from
/// `ChaCha8Rng::seed_from_u64(seed)`: i.i.d. values uniform on `[lo, up)`
/// (drawn in f64, then cast to `T`), the same for the same arguments.
pub fn uniform<T: FloatDType, S: Into<Shape>>(
    seed: u64,
    lo: T,
    up: T,
    shape: S,
    dev: &Device,
) -> Tensor {
    let shape = shape.into();
    let (lo, up) = (lo.to_f64(), up.to_f64());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f64> = (0..shape.elem_count())
        .map(|_| rng.gen_range(lo..up))
        .collect();
    from_f64(v, shape, T::DTYPE, dev)
}

/// The f64 values `v` as a tensor of `shape`, cast to `dtype`.
fn from_f64(v: Vec<f64>, shape: Shape, dtype: candle_core::DType, dev: &Device) -> Tensor {
    Tensor::from_vec(v, shape, dev)
        .and_then(|t| t.to_dtype(dtype))
        .expect("seeded test tensor")
}

/// `n` values drawn uniformly from `[-1, 1)`.
pub fn uniform_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

/// Max-norm relative error `max|a − b| / max|b|` of two f32 slices of one length.
pub fn max_rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let s = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-20);
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
        / s
}
