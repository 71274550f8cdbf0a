//! [`ConvEncoder`]: Dreamer's image encoder, four 4×4 stride-2 convolutions
//! with ReLU and no padding (64 → 31 → 14 → 6 → 2), depths `d·[1, 2, 4, 8]`,
//! flattened to `2·2·8d` (1024 for d = 32). The four run as one op
//! ([`rlatte_nn::forward_chain`]): the same values as layer by layer, without
//! candle's gradient accumulator over each intermediate map.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_nn::{forward_chain, Conv2d, Conv2dConfig, WeightInit};

use crate::config::DreamerConfig;
use crate::error::Result;

/// Batches of at least this many frames run the layers as one chained op.
const CHAIN_MIN_BATCH: usize = 8;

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
        if x.dim(0)? >= CHAIN_MIN_BATCH {
            return forward_chain(&self.convs, x, 1.0, true);
        }
        // acting: a frame or a few, whose backward is never taken; the
        // chain would first pack all four layers' parameters into one
        let mut h = x.clone();
        for c in &self.convs {
            h = c.forward(&h)?;
        }
        h.flatten_from(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rlatte_nn::ParamGroup;

    fn bits(t: &Tensor) -> Vec<u32> {
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn the_chained_encoder_equals_its_layers_one_by_one() {
        let dev = Device::Cpu;
        let g = ParamGroup::new(2, &dev);
        let cfg = DreamerConfig {
            cnn_depth: 4,
            ..DreamerConfig::default()
        };
        let enc = ConvEncoder::new(&cfg, g.vb()).unwrap();
        let x = Var::from_tensor(
            &(Tensor::rand(0f32, 1.0, (CHAIN_MIN_BATCH + 1, 3, 64, 64), &dev).unwrap() - 0.5)
                .unwrap(),
        )
        .unwrap();
        // a batch of CHAIN_MIN_BATCH or more takes the chain
        let chained = enc.forward(&x).unwrap();
        let mut h = x.as_tensor().clone();
        for c in &enc.convs {
            h = c.forward(&h).unwrap();
        }
        let apart = h.flatten_from(1).unwrap();
        assert_eq!(chained.dims(), &[CHAIN_MIN_BATCH + 1, enc.embed_size()]);
        assert_eq!(bits(&chained), bits(&apart));
        let r = Tensor::rand(-1f32, 1.0, chained.dims(), &dev).unwrap();
        let gc = (&chained * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let ga = (&apart * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_eq!(g.vars().len(), 8);
        for v in g.vars() {
            let (a, b) = (gc.get(&v).unwrap(), ga.get(&v).unwrap());
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
            let s = b.abs().unwrap().max_all().unwrap();
            let (d, s) = (d.to_scalar::<f32>().unwrap(), s.to_scalar::<f32>().unwrap());
            assert!(s > 0.0 && d <= 1e-6 * s, "{d} vs {s}");
        }
        // the first layer takes no input gradient (the frames)
        assert!(gc.get(&x).is_none());
    }
}
