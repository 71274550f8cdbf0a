//! Helpers shared by the integration tests of rlatte-nn.

use candle_core::Tensor;

/// Max-norm relative error `max|a − b| / max|b|` of two f32 tensors of one shape.
pub fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let s = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f32>().unwrap() / s.to_scalar::<f32>().unwrap().max(1e-20)
}
