//! [`Conv2d`]: a square-kernel convolution with RAD's delta-orthogonal init,
//! optional fused ReLU, computed by [`crate::kernels::conv2d`].

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::init;
use crate::kernels::{self, Compute, ConvParams};

/// Configuration of a [`Conv2d`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Conv2dConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride in both dimensions.
    pub stride: usize,
    /// Zero padding on each side.
    pub padding: usize,
    /// Apply ReLU after the bias (fused in the kernel where possible).
    pub relu: bool,
    /// Whether the input needs a gradient (false for a layer fed the observation).
    pub input_grad: bool,
    /// Gain of the centre tap's orthogonal init (√2 for ReLU layers, RAD's choice
    /// for every conv).
    pub gain: f64,
    /// How the kernel is initialised (RAD's delta-orthogonal unless chosen otherwise).
    pub init: init::WeightInit,
    /// Precision and kernels of the convolution (fp32 on the fast kernels
    /// unless chosen otherwise).
    pub compute: Compute,
}

impl Default for Conv2dConfig {
    fn default() -> Self {
        Self {
            in_channels: 1,
            out_channels: 1,
            kernel: 3,
            stride: 1,
            padding: 0,
            relu: true,
            input_grad: true,
            gain: init::RELU_GAIN,
            init: init::WeightInit::Orthogonal,
            compute: Compute::default(),
        }
    }
}

impl Conv2dConfig {
    /// Output spatial size for an input of size `input`, or `None` if the input
    /// is smaller than the kernel.
    pub fn output_size(&self, input: usize) -> Option<usize> {
        let padded = input + 2 * self.padding;
        if padded < self.kernel || self.stride == 0 {
            return None;
        }
        Some((padded - self.kernel) / self.stride + 1)
    }
}

/// A 2-D convolution; parameters `weight: [out, in, k, k]` and `bias: [out]`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
    cfg: Conv2dConfig,
}

impl Conv2d {
    /// Build (or reuse from `vb`) the parameters `weight` and `bias`.
    pub fn new(cfg: &Conv2dConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.in_channels == 0 || cfg.out_channels == 0 {
            return Err(NnError::config(
                "in_channels/out_channels",
                "a conv layer needs at least one channel",
            ));
        }
        if cfg.kernel == 0 {
            return Err(NnError::config("kernel", "kernel size must be at least 1"));
        }
        if cfg.stride == 0 {
            return Err(NnError::config("stride", "stride must be at least 1"));
        }
        let weight = match cfg.init {
            init::WeightInit::Orthogonal => init::delta_orthogonal(
                &vb,
                cfg.out_channels,
                cfg.in_channels,
                cfg.kernel,
                "weight",
                cfg.gain,
            )?,
            init::WeightInit::GlorotUniform => {
                let taps = cfg.kernel * cfg.kernel;
                init::glorot_uniform(
                    &vb,
                    &[cfg.out_channels, cfg.in_channels, cfg.kernel, cfg.kernel],
                    cfg.in_channels * taps,
                    cfg.out_channels * taps,
                    "weight",
                )?
            }
        };
        let bias = init::zeros(&vb, &[cfg.out_channels], "bias")?;
        Ok(Self {
            weight,
            bias,
            cfg: *cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Conv2dConfig {
        &self.cfg
    }

    /// The kernel `[out, in, k, k]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// `forward(input_scale · x)`, computed as a convolution of `x` with
    /// `input_scale · weight`: the scale touches the weights, not the whole
    /// input (for observations scaled by 1/255 inside the encoder, a 32 MB
    /// pass per batch of 128). Gradients reach the weight through the scale.
    pub fn forward_scaled(&self, x: &Tensor, input_scale: f64) -> candle_core::Result<Tensor> {
        self.conv(x, &(&self.weight * input_scale)?)
    }

    fn conv(&self, x: &Tensor, weight: &Tensor) -> candle_core::Result<Tensor> {
        kernels::conv2d(
            x,
            weight,
            Some(&self.bias),
            ConvParams {
                stride: self.cfg.stride,
                padding: self.cfg.padding,
                relu: self.cfg.relu,
                input_grad: self.cfg.input_grad,
                compute: self.cfg.compute,
            },
        )
    }
}

/// `convs[L−1](… convs[0](input_scale · x))` as one op
/// ([`kernels::conv_chain`]: no gradient accumulators between the layers;
/// `flat` gives `[B, C·H'·W']`). The scale goes into the first layer's
/// weights, as in [`Conv2d::forward_scaled`]. The same values as applying the
/// layers one by one. Errors on an empty `convs`.
pub fn forward_chain(
    convs: &[Conv2d],
    x: &Tensor,
    input_scale: f64,
    flat: bool,
) -> candle_core::Result<Tensor> {
    let Some(first) = convs.first() else {
        return Err(candle_core::Error::Msg("forward_chain: no layers".into()));
    };
    let scaled = if input_scale == 1.0 {
        first.weight.clone()
    } else {
        (&first.weight * input_scale)?
    };
    let layers: Vec<kernels::ChainLayer<'_>> = convs
        .iter()
        .enumerate()
        .map(|(i, c)| kernels::ChainLayer {
            weight: if i == 0 { &scaled } else { &c.weight },
            bias: &c.bias,
            params: ConvParams {
                stride: c.cfg.stride,
                padding: c.cfg.padding,
                relu: c.cfg.relu,
                input_grad: c.cfg.input_grad,
                compute: c.cfg.compute,
            },
        })
        .collect();
    kernels::conv_chain(x, &layers, flat)
}

impl Module for Conv2d {
    /// `x: [B, in, H, W] → [B, out, H', W']`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.conv(x, &self.weight)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamGroup;
    use crate::test_util::{randn, uniform};
    use candle_core::{DType, Device};

    #[test]
    fn forward_scaled_equals_forward_of_the_scaled_input_with_gradients() {
        let g = ParamGroup::with_dtype(3, DType::F64, &Device::Cpu);
        let cfg = Conv2dConfig {
            in_channels: 3,
            out_channels: 4,
            kernel: 3,
            stride: 2,
            input_grad: false,
            ..Conv2dConfig::default()
        };
        let conv = Conv2d::new(&cfg, g.vb().pp("c")).unwrap();
        let x = uniform(131, 0.0f64, 255.0, (2, 3, 9, 9), &Device::Cpu);
        let r = randn(132, 0.0f64, 1.0, (2, 4, 4, 4), &Device::Cpu);
        let run = |scaled: bool| {
            let y = if scaled {
                conv.forward_scaled(&x, 1.0 / 255.0).unwrap()
            } else {
                conv.forward(&(&x / 255.0).unwrap()).unwrap()
            };
            let grads = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            let gw = grads.get(conv.weight()).unwrap().clone();
            (y, gw)
        };
        let ((y1, g1), (y0, g0)) = (run(true), run(false));
        let max = |t: Tensor| {
            t.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        assert!(max((&y1 - &y0).unwrap()) < 1e-12 * max(y0.clone()).max(1.0));
        assert!(max(g0.clone()) > 1e-3, "vacuous");
        assert!(max((&g1 - &g0).unwrap()) < 1e-12 * max(g0));
    }

    #[test]
    fn matches_candle_conv_with_bias_and_relu() {
        let dev = Device::Cpu;
        let g = ParamGroup::new(0, &dev);
        let cfg = Conv2dConfig {
            in_channels: 3,
            out_channels: 4,
            stride: 2,
            ..Conv2dConfig::default()
        };
        let c = Conv2d::new(&cfg, g.vb()).unwrap();
        // Give the kernel and bias arbitrary values so every tap matters.
        g.get("weight")
            .unwrap()
            .set(&randn(133, 0f32, 1.0, (4, 3, 3, 3), &dev))
            .unwrap();
        g.get("bias")
            .unwrap()
            .set(&Tensor::new(&[0.5f32, -0.5, 0.0, 1.0], &dev).unwrap())
            .unwrap();
        let x = randn(134, 0f32, 1.0, (2, 3, 9, 9), &dev);
        let y = c.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 4, 4, 4]);
        assert_eq!(cfg.output_size(9), Some(4));
        let want = x
            .conv2d(c.weight(), 0, 2, 1, 1)
            .unwrap()
            .broadcast_add(&c.bias().reshape((1, 4, 1, 1)).unwrap())
            .unwrap()
            .relu()
            .unwrap();
        let d = (y - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn bad_configs_are_errors() {
        let g = ParamGroup::new(0, &Device::Cpu);
        for cfg in [
            Conv2dConfig {
                in_channels: 0,
                ..Conv2dConfig::default()
            },
            Conv2dConfig {
                kernel: 0,
                ..Conv2dConfig::default()
            },
            Conv2dConfig {
                stride: 0,
                ..Conv2dConfig::default()
            },
        ] {
            assert!(Conv2d::new(&cfg, g.vb()).is_err());
        }
        assert_eq!(Conv2dConfig::default().output_size(2), None);
        let _ = DType::F32;
    }
}
