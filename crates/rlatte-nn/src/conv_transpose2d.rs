//! [`ConvTranspose2d`]: a square-kernel transposed convolution (the adjoint of
//! a strided convolution, upsampling `H → (H − 1)·s + k` without padding), as
//! Dreamer's image decoder uses it, with Glorot-uniform or orthogonal init and
//! an optional ReLU.
//!
//! The computation is [`crate::kernels::conv_transpose2d`] (im2col / col2im
//! and GEMMs, with backward) for f32 CPU tensors, candle's own
//! `conv_transpose2d` otherwise.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::init::{self, WeightInit};

/// Configuration of a [`ConvTranspose2d`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConvTranspose2dConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride in both dimensions.
    pub stride: usize,
    /// Apply ReLU after the bias.
    pub relu: bool,
    /// How the kernel is initialised ([`WeightInit::Orthogonal`] puts an
    /// orthogonal `[out, in]` matrix × √2 on the centre tap).
    pub init: WeightInit,
}

impl Default for ConvTranspose2dConfig {
    fn default() -> Self {
        Self {
            in_channels: 1,
            out_channels: 1,
            kernel: 5,
            stride: 2,
            relu: true,
            init: WeightInit::GlorotUniform,
        }
    }
}

impl ConvTranspose2dConfig {
    /// Output spatial size for an input of size `input`: `(input − 1)·s + k`.
    pub fn output_size(&self, input: usize) -> usize {
        (input.max(1) - 1) * self.stride + self.kernel
    }
}

/// A transposed convolution; parameters `weight: [in, out, k, k]` (candle's
/// layout for transposed kernels) and `bias: [out]`.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    cfg: ConvTranspose2dConfig,
}

impl ConvTranspose2d {
    /// Build (or reuse from `vb`) the parameters `weight` and `bias`.
    pub fn new(cfg: &ConvTranspose2dConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.in_channels == 0 || cfg.out_channels == 0 {
            return Err(NnError::config(
                "in_channels/out_channels",
                "a transposed conv layer needs at least one channel",
            ));
        }
        if cfg.kernel == 0 || cfg.stride == 0 {
            return Err(NnError::config(
                "kernel/stride",
                "kernel size and stride must be at least 1",
            ));
        }
        let (i, o, k) = (cfg.in_channels, cfg.out_channels, cfg.kernel);
        let weight = match cfg.init {
            WeightInit::GlorotUniform => {
                init::glorot_uniform(&vb, &[i, o, k, k], o * k * k, i * k * k, "weight")?
            }
            WeightInit::Orthogonal => {
                // The same delta-orthogonal kernel as a conv from `out` to
                // `in` channels, which is the layout of a transposed kernel.
                init::delta_orthogonal(&vb, i, o, k, "weight", init::RELU_GAIN)?
            }
        };
        let bias = init::zeros(&vb, &[o], "bias")?;
        Ok(Self {
            weight,
            bias,
            cfg: *cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ConvTranspose2dConfig {
        &self.cfg
    }

    /// The kernel `[in, out, k, k]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `[out]`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }
}

/// `layers[L−1](… layers[0](x))` as one op
/// ([`crate::kernels::conv_transpose2d_chain`]: no gradient accumulators
/// between the layers); the same values as applying them one by one.
pub fn forward_transpose_chain(
    layers: &[ConvTranspose2d],
    x: &Tensor,
) -> candle_core::Result<Tensor> {
    let chain: Vec<crate::kernels::TransposeLayer<'_>> = layers
        .iter()
        .map(|l| crate::kernels::TransposeLayer {
            weight: &l.weight,
            bias: &l.bias,
            stride: l.cfg.stride,
            relu: l.cfg.relu,
        })
        .collect();
    crate::kernels::conv_transpose2d_chain(x, &chain)
}

impl Module for ConvTranspose2d {
    /// `x: [B, in, H, W] → [B, out, (H−1)s+k, (W−1)s+k]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        crate::kernels::conv_transpose2d_bias(
            x,
            &self.weight,
            &self.bias,
            self.cfg.stride,
            self.cfg.relu,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamGroup;
    use crate::test_util::randn;
    use candle_core::{DType, Device, Var};

    /// `out[b,o,y·s+ky,x·s+kx] += in[b,i,y,x] · w[i,o,ky,kx]`, in f64 loops.
    fn by_definition(x: &Tensor, w: &Tensor, bias: &Tensor, s: usize) -> Vec<f64> {
        let (b, ci, h, wd) = x.dims4().unwrap();
        let (_, co, k, _) = w.dims4().unwrap();
        let xv = x.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let wv = w.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let bv = bias.to_vec1::<f64>().unwrap();
        let (oh, ow) = ((h - 1) * s + k, (wd - 1) * s + k);
        let mut out = vec![0.0; b * co * oh * ow];
        for n in 0..b {
            for o in 0..co {
                for p in 0..oh * ow {
                    out[(n * co + o) * oh * ow + p] = bv[o];
                }
                for i in 0..ci {
                    for y in 0..h {
                        for xx in 0..wd {
                            let v = xv[((n * ci + i) * h + y) * wd + xx];
                            for ky in 0..k {
                                for kx in 0..k {
                                    let wt = wv[((i * co + o) * k + ky) * k + kx];
                                    out[((n * co + o) * oh + y * s + ky) * ow + xx * s + kx] +=
                                        v * wt;
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn forward_equals_the_definition_and_sizes_follow_dreamers_decoder() {
        let dev = Device::Cpu;
        let g = ParamGroup::with_dtype(2, DType::F64, &dev);
        let cfg = ConvTranspose2dConfig {
            in_channels: 3,
            out_channels: 2,
            kernel: 5,
            stride: 2,
            relu: false,
            init: WeightInit::GlorotUniform,
        };
        let layer = ConvTranspose2d::new(&cfg, g.vb()).unwrap();
        g.get("bias")
            .unwrap()
            .set(&Tensor::new(&[0.3f64, -0.2], &dev).unwrap())
            .unwrap();
        let x = randn(9, 0f64, 1.0, (2, 3, 4, 3), &dev);
        let y = layer.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 2, 11, 9]);
        let want = by_definition(&x, layer.weight(), layer.bias(), 2);
        let got = y.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let err = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "max error {err}");
        // Dreamer's decoder: 1 → 5 → 13 → 30 → 64 with kernels 5, 5, 6, 6.
        let mut size = 1;
        for k in [5, 5, 6, 6] {
            size = ConvTranspose2dConfig { kernel: k, ..cfg }.output_size(size);
        }
        assert_eq!(size, 64);
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let g = ParamGroup::with_dtype(4, DType::F64, &dev);
        let cfg = ConvTranspose2dConfig {
            in_channels: 3,
            out_channels: 2,
            kernel: 4,
            stride: 2,
            relu: true,
            init: WeightInit::GlorotUniform,
        };
        let layer = ConvTranspose2d::new(&cfg, g.vb()).unwrap();
        g.get("bias")
            .unwrap()
            .set(&Tensor::new(&[0.1f64, -0.1], &dev).unwrap())
            .unwrap();
        let x = Var::from_tensor(&randn(8, 0f64, 1.0, (2, 3, 3, 5), &dev)).unwrap();
        let target = randn(10, 0f64, 1.0, (2, 2, 8, 12), &dev);
        let mut vars = vec![x.clone()];
        vars.extend(g.vars());
        let report = crate::gradcheck::check_gradients(
            &vars,
            || (layer.forward(x.as_tensor())? - &target)?.sqr()?.sum_all(),
            1e-6,
            60,
        )
        .unwrap();
        assert!(report.max_rel_err < 1e-6, "{report:?}");
        assert!(report.max_abs_grad > 0.1, "{report:?}");
    }

    #[test]
    fn glorot_limit_counts_the_receptive_field_and_bad_sizes_are_errors() {
        let g = ParamGroup::new(1, &Device::Cpu);
        let cfg = ConvTranspose2dConfig {
            in_channels: 32,
            out_channels: 3,
            kernel: 6,
            ..ConvTranspose2dConfig::default()
        };
        let layer = ConvTranspose2d::new(&cfg, g.vb()).unwrap();
        let w = layer
            .weight()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let limit = (6.0f32 / (35.0 * 36.0)).sqrt();
        assert!(w.iter().all(|v| v.abs() <= limit));
        assert!(w.iter().any(|v| v.abs() > 0.9 * limit));
        assert!(ConvTranspose2d::new(&ConvTranspose2dConfig { stride: 0, ..cfg }, g.vb()).is_err());
    }

    #[test]
    fn the_fast_f32_op_matches_candles_forward_and_gradients() {
        let dev = Device::Cpu;
        // (batch, in, out, k, stride, h, w): the decoder's 1×1 first layer,
        // batch 1, odd sizes; batches of 23 and 37 put several samples into
        // each GEMM (inputs of 25 and 12 positions), the last group short,
        // on one thread as on several.
        for (n, (b, i, o, k, s, h, w)) in [
            (5, 16, 8, 5, 2, 1, 1),
            (1, 3, 2, 6, 2, 5, 4),
            (3, 7, 5, 4, 3, 3, 6),
            (2, 4, 3, 5, 1, 2, 3),
            (23, 6, 4, 5, 2, 5, 5),
            (37, 5, 3, 6, 2, 3, 4),
        ]
        .into_iter()
        .enumerate()
        {
            let x = Var::from_tensor(&randn(n as u64, 0f32, 1.0, (b, i, h, w), &dev)).unwrap();
            let wt =
                Var::from_tensor(&randn(50 + n as u64, 0f32, 0.3, (i, o, k, k), &dev)).unwrap();
            let fast = crate::kernels::conv_transpose2d(x.as_tensor(), wt.as_tensor(), s).unwrap();
            let slow = x
                .as_tensor()
                .conv_transpose2d(wt.as_tensor(), 0, 0, s, 1)
                .unwrap();
            assert_eq!(fast.dims(), slow.dims());
            let target = randn(99, 0f32, 1.0, fast.dims(), &dev);
            let close = |a: &Tensor, b: &Tensor, what: &str| {
                let scale = b
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    .max(1.0);
                let d = (a - b)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(d <= 1e-4 * scale, "case {n} {what}: {d} (scale {scale})");
            };
            close(&fast, &slow, "forward");
            let loss = |y: &Tensor| (y * &target).unwrap().sum_all().unwrap();
            let gf = loss(&fast).backward().unwrap();
            let gs = loss(&slow).backward().unwrap();
            for (v, what) in [(&x, "input gradient"), (&wt, "kernel gradient")] {
                close(
                    gf.get(v.as_tensor()).unwrap(),
                    gs.get(v.as_tensor()).unwrap(),
                    what,
                );
            }
        }
    }

    #[test]
    fn the_fused_bias_and_relu_match_candles_ops_forward_and_gradients() {
        let dev = Device::Cpu;
        for (n, (b, i, o, k, s, h, w, relu)) in [
            (
                5usize, 16usize, 8usize, 5usize, 2usize, 1usize, 1usize, true,
            ),
            (3, 7, 5, 4, 3, 3, 6, false),
            (23, 6, 4, 5, 2, 5, 5, true),
            (2, 4, 3, 6, 2, 13, 13, false),
        ]
        .into_iter()
        .enumerate()
        {
            let x = Var::from_tensor(&randn(n as u64, 0f32, 1.0, (b, i, h, w), &dev)).unwrap();
            let wt =
                Var::from_tensor(&randn(60 + n as u64, 0f32, 0.3, (i, o, k, k), &dev)).unwrap();
            let bias = Var::from_tensor(&randn(70 + n as u64, 0f32, 0.5, o, &dev)).unwrap();
            let fused = crate::kernels::conv_transpose2d_bias(
                x.as_tensor(),
                wt.as_tensor(),
                bias.as_tensor(),
                s,
                relu,
            )
            .unwrap();
            let plain = x
                .as_tensor()
                .conv_transpose2d(wt.as_tensor(), 0, 0, s, 1)
                .unwrap()
                .broadcast_add(&bias.as_tensor().reshape((1, o, 1, 1)).unwrap())
                .unwrap();
            let plain = if relu { plain.relu().unwrap() } else { plain };
            let target = randn(98, 0f32, 1.0, fused.dims(), &dev);
            let max_abs = |t: &Tensor| {
                t.abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            };
            let close = |a: &Tensor, b: &Tensor, what: &str| {
                let d = max_abs(&(a - b).unwrap());
                let scale = max_abs(b).max(1.0);
                assert!(d <= 1e-4 * scale, "case {n} {what}: {d} (scale {scale})");
            };
            close(&fused, &plain, "forward");
            if relu {
                // some outputs clamped, some not
                let v = fused.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(v.contains(&0.0) && v.iter().any(|&v| v > 0.0));
            }
            let loss = |y: &Tensor| (y * &target).unwrap().sum_all().unwrap();
            let gf = loss(&fused).backward().unwrap();
            let gp = loss(&plain).backward().unwrap();
            for (v, what) in [(&x, "input"), (&wt, "kernel"), (&bias, "bias")] {
                close(
                    gf.get(v.as_tensor()).unwrap(),
                    gp.get(v.as_tensor()).unwrap(),
                    what,
                );
            }
        }
        // a bias of the wrong length is an error
        let x = randn(1, 0f32, 1.0, (1, 2, 3, 3), &dev);
        let wt = randn(2, 0f32, 1.0, (2, 4, 3, 3), &dev);
        let b = randn(3, 0f32, 1.0, 3, &dev);
        assert!(crate::kernels::conv_transpose2d_bias(&x, &wt, &b, 2, true).is_err());
    }
}
