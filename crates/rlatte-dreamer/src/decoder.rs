//! [`ConvDecoder`]: Dreamer's image decoder, a dense layer from the model
//! state to `32d` features viewed as a 1×1 image, then transposed
//! convolutions with kernels 5, 5, 6, 6, stride 2, depths `4d, 2d, d, 3`
//! (1 → 5 → 13 → 30 → 64), ReLU between them: the mean of a unit-variance
//! Gaussian over the frame.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_nn::{
    forward_transpose_chain, ConvTranspose2d, ConvTranspose2dConfig, Linear, LinearConfig,
    WeightInit,
};

use crate::config::DreamerConfig;
use crate::error::Result;

/// The image decoder; parameters `fc.{weight,bias}` and `deconv{0..3}.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct ConvDecoder {
    fc: Linear,
    deconvs: Vec<ConvTranspose2d>,
    width: usize,
}

impl ConvDecoder {
    /// Build (or reuse from `vb`) the layers.
    pub fn new(cfg: &DreamerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.cnn_depth;
        let width = 32 * d;
        let fc = Linear::new(
            &LinearConfig {
                init: WeightInit::GlorotUniform,
                kernels: cfg.compute.kernels,
                ..LinearConfig::new(cfg.feature_size(), width)
            },
            vb.pp("fc"),
        )?;
        let mut deconvs = Vec::with_capacity(4);
        let mut channels = width;
        for (i, (out, k)) in [(4 * d, 5), (2 * d, 5), (d, 6), (3, 6)]
            .into_iter()
            .enumerate()
        {
            let c = ConvTranspose2dConfig {
                in_channels: channels,
                out_channels: out,
                kernel: k,
                stride: 2,
                relu: i < 3,
                init: WeightInit::GlorotUniform,
            };
            channels = out;
            deconvs.push(ConvTranspose2d::new(&c, vb.pp(format!("deconv{i}")))?);
        }
        Ok(Self { fc, deconvs, width })
    }
}

impl Module for ConvDecoder {
    /// `feat: [N, stoch + deter]` → image mean `[N, 3, 64, 64]`.
    fn forward(&self, feat: &Tensor) -> candle_core::Result<Tensor> {
        let n = feat.dim(0)?;
        let h = self.fc.forward(feat)?.reshape((n, self.width, 1, 1))?;
        // one op: no gradient accumulators over the maps between the layers
        forward_transpose_chain(&self.deconvs, &h)
    }
}
