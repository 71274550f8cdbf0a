//! [`ConvEncoder`]: Dreamer's image encoder, four 4×4 stride-2 convolutions
//! with ReLU and no padding (64 → 31 → 14 → 6 → 2), depths `d·[1, 2, 4, 8]`,
//! flattened to `2·2·8d` (1024 for d = 32).

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_nn::{Conv2d, Conv2dConfig, WeightInit};

use crate::config::DreamerConfig;
use crate::error::Result;

/// The image encoder; parameters `conv{0..3}.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct ConvEncoder {
    convs: Vec<Conv2d>,
    embed_size: usize,
}

impl ConvEncoder {
    /// Build (or reuse from `vb`) the four convolutions.
    pub fn new(cfg: &DreamerConfig, vb: VarBuilder) -> Result<Self> {
        let mut convs = Vec::with_capacity(4);
        let mut channels = 3;
        let mut size = cfg.image_size;
        for (i, mult) in [1, 2, 4, 8].into_iter().enumerate() {
            let c = Conv2dConfig {
                in_channels: channels,
                out_channels: cfg.cnn_depth * mult,
                kernel: 4,
                stride: 2,
                padding: 0,
                relu: true,
                input_grad: i > 0,
                init: WeightInit::GlorotUniform,
                compute: cfg.compute,
                ..Conv2dConfig::default()
            };
            size = c.output_size(size).unwrap_or(0);
            channels = c.out_channels;
            convs.push(Conv2d::new(&c, vb.pp(format!("conv{i}")))?);
        }
        Ok(Self {
            convs,
            embed_size: channels * size * size,
        })
    }

    /// Length of the embedding (1024 by default).
    pub fn embed_size(&self) -> usize {
        self.embed_size
    }
}

impl Module for ConvEncoder {
    /// `x: [N, 3, 64, 64]` (already scaled to `x/255 − ½`) → `[N, embed]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for c in &self.convs {
            h = c.forward(&h)?;
        }
        h.flatten_from(1)
    }
}
