//! Spatial softmax: a softmax over the H·W positions of each sample and
//! channel of a `[B, C, H, W]` map, built from differentiable ops
//! (`candle_nn::ops::softmax_last_dim` records no backward).

use candle_core::{Module, Tensor, D};

/// Differentiable softmax over the last dimension. The max subtracted for
/// stability is detached: softmax is shift invariant, so this changes no
/// gradient.
pub fn softmax_last_dim(x: &Tensor) -> candle_core::Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

/// Softmax over H·W for each `(b, c)` of `x: [B, C, H, W]`; same shape out,
/// each `[b, c, :, :]` slice sums to 1.
pub fn spatial_softmax(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    softmax_last_dim(&x.reshape((b, c, h * w))?)?.reshape((b, c, h, w))
}

/// [`spatial_softmax`] as a parameterless `Module`.
#[derive(Debug, Clone, Copy, Default)]
pub struct SpatialSoftmax;

impl Module for SpatialSoftmax {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        spatial_softmax(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use crate::test_util::randn;
    use candle_core::{Device, Var};

    #[test]
    fn sums_to_one_per_sample_and_channel_and_matches_candle() {
        let dev = Device::Cpu;
        let x = randn(141, 0f32, 4.0, (2, 3, 5, 4), &dev);
        let y = spatial_softmax(&x).unwrap();
        let s = y
            .sum((2, 3))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(s.len(), 6);
        assert!(s.iter().all(|v| (v - 1.0).abs() < 1e-5));
        let r = candle_nn::ops::softmax(&x.reshape((2, 3, 20)).unwrap(), D::Minus1)
            .unwrap()
            .reshape((2, 3, 5, 4))
            .unwrap();
        let d = (y - r)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6);
        // Large inputs do not overflow.
        let big = (x * 1000.0).unwrap();
        let yb = spatial_softmax(&big)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(yb.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn gradient_check_f64() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&randn(142, 0f64, 1.5, (2, 2, 3, 3), &dev)).unwrap();
        let r = randn(143, 0f64, 1.0, (2, 2, 3, 3), &dev);
        let rep = check_gradients(
            std::slice::from_ref(&x),
            || spatial_softmax(x.as_tensor())?.mul(&r)?.sum_all(),
            1e-6,
            100,
        )
        .unwrap();
        assert_eq!(rep.checked, 36);
        assert!(rep.max_abs_grad > 1e-2);
        assert!(rep.max_rel_err < 1e-7, "{rep:?}");
    }
}
