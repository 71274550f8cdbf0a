//! Helpers shared by the integration tests of rlatte-nn: a relative error, and
//! the seeded `randn` / `uniform` stand-ins for candle's unseeded
//! `Tensor::randn` / `Tensor::rand`, included from `src/test_util.rs` so the
//! unit and integration tests share one definition.
// Each test binary uses only some of these helpers.
#![allow(dead_code)]

use candle_core::Tensor;

#[path = "../../src/test_util.rs"]
mod test_util;
#[allow(unused_imports)] // no integration test uses `uniform` yet
pub use test_util::{randn, uniform};

/// Max-norm relative error `max|a − b| / max|b|` of two f32 tensors of one shape.
pub fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let s = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f32>().unwrap() / s.to_scalar::<f32>().unwrap().max(1e-20)
}
