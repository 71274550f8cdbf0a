//! [`conv_transpose2d_chain`]: a run of transposed convolutions (each with
//! its bias and optional ReLU) as one candle op, forward and backward: the
//! decoder's counterpart of [`super::conv_chain`].
//!
//! Each layer runs exactly what [`super::conv_transpose2d_bias`] runs for
//! it, so values and gradients are those of the layers applied one by one;
//! but the input gradient of layer l goes straight into layer l−1's
//! backward, with no candle gradient accumulator (`zeros_like` + `add`) over
//! the maps between them (Dreamer's decoder: 2,500 frames of 128 × 5 × 5,
//! 64 × 13 × 13 and 32 × 30 × 30, about 430 MB per step). The op keeps those
//! maps for its backward until the graph is dropped. Other devices and
//! dtypes compose the layers.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, DType, Error, Layout, Result, Shape, Tensor};

use super::conv_op::{f32_slice, with_cpu_f32};
use super::conv_transpose::{geometry_of, BiasedConvTranspose};

/// One layer of a [`conv_transpose2d_chain`].
#[derive(Debug, Clone, Copy)]
pub struct TransposeLayer<'a> {
    /// `[C_in, C_out, K, K]`.
    pub weight: &'a Tensor,
    /// `[C_out]`.
    pub bias: &'a Tensor,
    /// Stride (no padding, no output padding).
    pub stride: usize,
    /// ReLU after the bias.
    pub relu: bool,
}

/// `layers[L−1](… layers[0](x))` for `x: [B, C, H, W]`, each layer
/// `relu?(conv_transpose2d(·, w, stride) + b)`; differentiable with respect
/// to `x` and every weight and bias. The same values as
/// [`super::conv_transpose2d_bias`] layer by layer.
pub fn conv_transpose2d_chain(x: &Tensor, layers: &[TransposeLayer<'_>]) -> Result<Tensor> {
    if layers.is_empty() {
        return Err(Error::Msg("conv_transpose2d_chain: no layers".into()));
    }
    let fast = x.device().is_cpu()
        && x.dtype() == DType::F32
        && layers.iter().all(|l| {
            [l.weight, l.bias]
                .iter()
                .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
        });
    if !fast {
        let mut y = x.clone();
        for l in layers {
            y = super::conv_transpose2d_bias(&y, l.weight, l.bias, l.stride, l.relu)?;
        }
        return Ok(y);
    }
    let mut shape = x.dims4()?;
    let mut ops = Vec::with_capacity(layers.len());
    let mut parts = Vec::with_capacity(2 * layers.len());
    for l in layers {
        let inner = geometry_of(shape, l.weight.dims4()?, l.stride)?;
        let g = inner.geom;
        if l.bias.dims() != [g.c_in] {
            candle_core::bail!(
                "conv_transpose2d_chain: bias {:?} for {} output channels",
                l.bias.dims(),
                g.c_in
            );
        }
        shape = (g.batch, g.c_in, g.h, g.w);
        ops.push(BiasedConvTranspose {
            inner,
            relu: l.relu,
        });
        parts.push(l.weight.flatten_all()?);
        parts.push(l.bias.flatten_all()?);
    }
    let params = Tensor::cat(&parts, 0)?;
    x.contiguous()?.apply_op2(
        &params,
        Chain {
            layers: ops,
            acts: Mutex::new(Vec::new()),
        },
    )
}

/// The op: the layers and the maps between them (filled by the forward).
struct Chain {
    layers: Vec<BiasedConvTranspose>,
    /// Outputs of layers `0..L−1`.
    acts: Mutex<Vec<Vec<f32>>>,
}

impl Chain {
    /// `(offset, weight length, bias length)` of each layer's parameters in
    /// the packed vector `[w0, b0, w1, b1, …]`.
    fn offsets(&self) -> Vec<(usize, usize, usize)> {
        super::chain::packed_offsets(self.layers.iter().map(|l| {
            let g = &l.inner.geom;
            (g.c_out * g.kdim(), g.c_in)
        }))
    }

    fn param_len(&self) -> usize {
        self.offsets().last().map_or(0, |&(o, w, b)| o + w + b)
    }

    /// Elements of layer `l`'s input.
    fn input_len(&self, l: usize) -> usize {
        let g = &self.layers[l].inner.geom;
        g.batch * g.c_out * g.out_hw()
    }

    fn out_shape(&self) -> Shape {
        let g = &self.layers[self.layers.len() - 1].inner.geom;
        Shape::from((g.batch, g.c_in, g.h, g.w))
    }

    fn acts(&self) -> Result<std::sync::MutexGuard<'_, Vec<Vec<f32>>>> {
        self.acts
            .lock()
            .map_err(|_| Error::Msg("conv_transpose2d_chain: poisoned activations".into()))
    }
}

impl CustomOp2 for Chain {
    fn name(&self) -> &'static str {
        "rlatte-conv-transpose2d-chain"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "input")?;
        let params = f32_slice(s2, l2, "chain parameters")?;
        if x.len() != self.input_len(0) || params.len() != self.param_len() {
            return Err(Error::Msg(
                "conv_transpose2d_chain: operand sizes do not match the layers".into(),
            ));
        }
        let n = self.layers.len();
        let mut acts: Vec<Vec<f32>> = Vec::with_capacity(n - 1);
        let mut y = Vec::new();
        for (i, (l, (o, wl, bl))) in self.layers.iter().zip(self.offsets()).enumerate() {
            let (w, b) = (&params[o..o + wl], &params[o + wl..o + wl + bl]);
            let input: &[f32] = if i == 0 { x } else { &acts[i - 1] };
            y = l.forward_slices(input, w, b);
            if i + 1 < n {
                acts.push(std::mem::take(&mut y));
            }
        }
        *self.acts()? = acts;
        Ok((CpuStorage::F32(y), self.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (need_x, need_p) = (x.track_op(), params.track_op());
        if !(need_x || need_p) {
            return Ok((None, None));
        }
        let acts = self.acts()?;
        let (grad, res) = (grad.contiguous()?, res.contiguous()?);
        let offsets = self.offsets();
        let mut dparams = need_p.then(|| vec![0.0f32; self.param_len()]);
        let what = "conv_transpose2d_chain operand";
        let dx = with_cpu_f32(x, what, |xs| {
            with_cpu_f32(params, what, |ps| {
                with_cpu_f32(&res, what, |ys| {
                    with_cpu_f32(&grad, what, |dys| {
                        if dys.len() != ys.len() || xs.len() != self.input_len(0) {
                            return Err(Error::Msg(
                                "conv_transpose2d_chain: gradient size does not match".into(),
                            ));
                        }
                        let last = self.layers.len() - 1;
                        let mut dy: Option<Vec<f32>> = None;
                        for l in (0..=last).rev() {
                            let (o, wl, bl) = offsets[l];
                            let input: &[f32] = if l == 0 { xs } else { &acts[l - 1] };
                            let y: &[f32] = if l == last { ys } else { &acts[l] };
                            let dy_l: &[f32] = dy.as_deref().unwrap_or(dys);
                            let need = (l > 0 || need_x, need_p, need_p);
                            let (dx, dw, db) = self.layers[l].backward_slices(
                                input,
                                &ps[o..o + wl],
                                y,
                                dy_l,
                                need,
                            );
                            if let (Some(dp), Some(dw), Some(db)) = (dparams.as_mut(), dw, db) {
                                dp[o..o + wl].copy_from_slice(&dw);
                                dp[o + wl..o + wl + bl].copy_from_slice(&db);
                            }
                            dy = dx;
                        }
                        Ok(dy)
                    })
                })
            })
        })?;
        let dev = x.device();
        let dx = match dx {
            Some(v) if need_x => Some(Tensor::from_vec(v, x.dims(), dev)?),
            _ => None,
        };
        let dp = dparams
            .map(|v| Tensor::from_vec(v, params.dims(), dev))
            .transpose()?;
        Ok((dx, dp))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::randn;
    use candle_core::{Device, Var};

    /// The values (compared with `==`: equal bits, or zeros of either sign).
    fn bits(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// Dreamer's decoder shapes at a small depth: the chain against the
    /// layers one by one, forward bit for bit and every gradient.
    #[test]
    fn the_chain_equals_its_layers_one_by_one() {
        let dev = Device::Cpu;
        let (b, d) = (3, 4);
        let dims = [
            (32 * d, 4 * d, 5),
            (4 * d, 2 * d, 5),
            (2 * d, d, 6),
            (d, 3, 6),
        ];
        let vars: Vec<(Var, Var)> = dims
            .iter()
            .enumerate()
            .map(|(i, &(ci, co, k))| {
                let s = 1.0 / ((ci * k * k) as f32).sqrt();
                (
                    Var::from_tensor(&randn(10 + i as u64, 0f32, s, (ci, co, k, k), &dev)).unwrap(),
                    Var::from_tensor(&randn(20 + i as u64, 0f32, 0.1, co, &dev)).unwrap(),
                )
            })
            .collect();
        let layers: Vec<TransposeLayer<'_>> = vars
            .iter()
            .enumerate()
            .map(|(i, (w, bias))| TransposeLayer {
                weight: w.as_tensor(),
                bias: bias.as_tensor(),
                stride: 2,
                relu: i < 3,
            })
            .collect();
        let x = Var::from_tensor(&randn(1, 0f32, 1.0, (b, 32 * d, 1, 1), &dev)).unwrap();
        let chained = conv_transpose2d_chain(&x, &layers).unwrap();
        let mut h = x.as_tensor().clone();
        for l in &layers {
            h = crate::kernels::conv_transpose2d_bias(&h, l.weight, l.bias, 2, l.relu).unwrap();
        }
        assert_eq!(chained.dims(), &[b, 3, 64, 64]);
        assert_eq!(bits(&chained), bits(&h));
        let r = randn(2, 0f32, 1.0, (b, 3, 64, 64), &dev);
        let gc = (&chained * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let ga = (&h * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let mut all: Vec<&Var> = vec![&x];
        for (w, bias) in &vars {
            all.push(w);
            all.push(bias);
        }
        for v in all {
            let (a, c) = (gc.get(v).unwrap(), ga.get(v).unwrap());
            assert_eq!(bits(a), bits(c), "{:?}", v.dims());
            let n = c
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n > 0.0, "a vacuous gradient for {:?}", v.dims());
        }
        // an untracked input gets no gradient; parameters still do
        let y = conv_transpose2d_chain(&x.as_tensor().detach(), &layers).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none() && g.get(&vars[0].0).is_some());
        assert!(conv_transpose2d_chain(&x, &[]).is_err());
    }
}
