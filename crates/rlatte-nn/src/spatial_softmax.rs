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
