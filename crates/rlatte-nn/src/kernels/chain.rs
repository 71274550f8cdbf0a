//! [`conv_chain`]: a run of convolutions (each with its bias and optional
//! ReLU) as one candle op, forward and backward, on the fast CPU kernels.
//!
//! Why: candle's backward adds every gradient into a zero-filled
//! accumulator (`zeros_like` + `add`), so each activation between two
//! layers cost two extra passes over a 20–27 MB map per backward (at batch
//! 128; docs/benchmarks.md gives the time). As one
//! op, the input gradient of layer l goes straight into layer l−1's
//! backward as its output gradient. The intermediate activations, which the
//! backward needs (ReLU masks and weight-gradient inputs), are kept by the op
//! itself until the graph is dropped; the op's output may be the flattened
//! `[B, C·H·W]` map, which saves the reshape node (and its accumulator) in
//! front of an encoder head.
//!
//! Each layer runs exactly what [`super::conv2d`] would run for it (the same
//! kernels, precision and fused ReLU), so the result is the same as the
//! composed layers; elsewhere (non-CPU devices, other dtypes, geometries the
//! fast path does not take) the layers are composed from [`super::conv2d`].

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, DType, Error, Layout, Result, Shape, Storage, Tensor};

use super::conv_cpu::GradMask;
use super::conv_op::{f32_slice, input_slice, FastConv2d, Input};
use super::im2col::ConvGeom;
use super::ConvParams;

/// One layer of a [`conv_chain`].
#[derive(Debug, Clone, Copy)]
pub struct ChainLayer<'a> {
    /// `[C_out, C_in, K, K]`.
    pub weight: &'a Tensor,
    /// `[C_out]`.
    pub bias: &'a Tensor,
    /// Stride, padding, ReLU, precision and kernels, and (first layer only)
    /// whether the chain's input needs a gradient; `input_grad` of the later
    /// layers is ignored (their inputs are inside the chain).
    pub params: ConvParams,
}

/// `layers[L−1](… layers[0](x))` for `x: [B, C_in, H, W]` (f32, or raw u8
/// pixels where the first layer's kernels take them, see
/// [`super::accepts_u8_input`]); `flat` returns `[B, C·H'·W']` instead of
/// `[B, C, H', W']`. Differentiable with respect to `x` (when the first
/// layer has `input_grad`) and every weight and bias. The same values as the
/// layers applied one by one with [`super::conv2d`].
pub fn conv_chain(x: &Tensor, layers: &[ChainLayer<'_>], flat: bool) -> Result<Tensor> {
    let Some(first) = layers.first() else {
        return Err(Error::Msg("conv_chain: no layers".into()));
    };
    let u8_ok = super::accepts_u8_input(x, first.weight, Some(first.bias), first.params);
    if x.dtype() == DType::U8 && !u8_ok {
        return conv_chain(&super::u8_converted(x, first.weight)?, layers, flat);
    }
    let Some(geoms) = fast_geometries(x, layers) else {
        // composed fallback: the same kernels (or candle's ops) layer by layer
        let mut y = x.clone();
        for (i, l) in layers.iter().enumerate() {
            let p = ConvParams {
                input_grad: i > 0 || l.params.input_grad,
                ..l.params
            };
            y = super::conv2d(&y, l.weight, Some(l.bias), p)?;
        }
        return if flat { y.flatten_from(1) } else { Ok(y) };
    };
    let isa = super::isa::vector_isa();
    let convs: Vec<FastConv2d> = geoms
        .iter()
        .zip(layers)
        .enumerate()
        .map(|(i, (&geom, l))| FastConv2d {
            geom,
            relu: l.params.relu,
            input_grad: i > 0 || l.params.input_grad,
            precision: l.params.compute.precision,
            direct: l.params.compute.kernels.direct(),
            winograd: l.params.compute.kernels.winograd(),
            isa,
        })
        .collect();
    // one packed parameter vector: [w0, b0, w1, b1, …]
    let mut parts = Vec::with_capacity(2 * layers.len());
    for l in layers {
        parts.push(l.weight.flatten_all()?);
        parts.push(l.bias.flatten_all()?);
    }
    let params = Tensor::cat(&parts, 0)?;
    let x = if first.params.input_grad {
        x.contiguous()?
    } else {
        x.detach().contiguous()?
    };
    x.apply_op2(
        &params,
        ConvChain {
            convs,
            flat,
            acts: Mutex::new(Vec::new()),
        },
    )
}

/// The geometry of every layer when the whole chain can run on the fast
/// CPU kernels.
fn fast_geometries(x: &Tensor, layers: &[ChainLayer<'_>]) -> Option<Vec<ConvGeom>> {
    if !x.device().is_cpu() || layers.iter().any(|l| !l.params.compute.kernels.fast()) {
        return None;
    }
    let (batch, mut c, mut h, mut w) = x.dims4().ok()?;
    let mut geoms = Vec::with_capacity(layers.len());
    for (i, l) in layers.iter().enumerate() {
        let dtypes_ok = l.weight.dtype() == DType::F32
            && l.bias.dtype() == DType::F32
            && l.weight.device().is_cpu()
            && l.bias.device().is_cpu();
        let (c_out, c_in, kh, kw) = l.weight.dims4().ok()?;
        if !dtypes_ok || c_in != c || kh != kw || l.bias.dims() != [c_out] {
            return None;
        }
        if i == 0 && !matches!(x.dtype(), DType::F32 | DType::U8) {
            return None;
        }
        let g = ConvGeom::new(batch, c, h, w, c_out, kh, l.params.stride, l.params.padding)?;
        (c, h, w) = (g.c_out, g.oh, g.ow);
        geoms.push(g);
    }
    Some(geoms)
}

/// The op: one [`FastConv2d`] per layer, and the activations between them
/// (filled by the forward, read by the backward).
struct ConvChain {
    convs: Vec<FastConv2d>,
    flat: bool,
    /// Outputs of layers `0..L−1` (the last one is the op's output).
    acts: Mutex<Vec<Vec<f32>>>,
}

impl ConvChain {
    /// Offsets of `(w_l, b_l)` in the packed parameters.
    fn offsets(&self) -> Vec<(usize, usize, usize)> {
        packed_offsets(
            self.convs
                .iter()
                .map(|c| (c.geom.c_out * c.geom.kdim(), c.geom.c_out)),
        )
    }

    fn param_len(&self) -> usize {
        self.offsets().last().map_or(0, |&(o, w, b)| o + w + b)
    }

    fn out_shape(&self) -> Shape {
        let g = self.convs[self.convs.len() - 1].geom;
        if self.flat {
            Shape::from((g.batch, g.c_out * g.oh * g.ow))
        } else {
            Shape::from((g.batch, g.c_out, g.oh, g.ow))
        }
    }
}

impl CustomOp2 for ConvChain {
    fn name(&self) -> &'static str {
        "rlatte-conv-chain"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = input_slice(s1, l1)?;
        let params = f32_slice(s2, l2, "chain parameters")?;
        let g0 = self.convs[0].geom;
        if x.len() != g0.batch * g0.in_len() || params.len() != self.param_len() {
            return Err(Error::Msg(
                "conv_chain: operand sizes do not match the layers".into(),
            ));
        }
        let mut acts: Vec<Vec<f32>> = Vec::with_capacity(self.convs.len() - 1);
        let mut y = Vec::new();
        for (i, (c, (o, wl, bl))) in self.convs.iter().zip(self.offsets()).enumerate() {
            let (w, b) = (&params[o..o + wl], &params[o + wl..o + wl + bl]);
            // layer i reads the op input, or layer i−1's output
            let input = if i == 0 { x } else { Input::F32(&acts[i - 1]) };
            y = c.forward(input, w, b)?;
            if i + 1 < self.convs.len() {
                acts.push(std::mem::take(&mut y));
            }
        }
        *self
            .acts
            .lock()
            .map_err(|_| Error::Msg("conv_chain: poisoned activations".into()))? = acts;
        Ok((CpuStorage::F32(y), self.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let need_x = self.convs[0].input_grad && x.track_op();
        let need_p = params.track_op();
        if !(need_x || need_p) {
            return Ok((None, None));
        }
        let acts = self
            .acts
            .lock()
            .map_err(|_| Error::Msg("conv_chain: poisoned activations".into()))?;
        let (grad, res) = (grad.contiguous()?, res.contiguous()?);
        let (xs, xl) = x.storage_and_layout();
        let Storage::Cpu(xs) = &*xs else {
            return Err(Error::Msg("conv_chain: input must live on the CPU".into()));
        };
        let xs = input_slice(xs, xl)?;
        let offsets = self.offsets();
        let mut dparams = need_p.then(|| vec![0.0f32; self.param_len()]);
        let dx = with_f32(params, |ps| {
            with_f32(&res, |ys| {
                with_f32(&grad, |dys| {
                    let last = self.convs.len() - 1;
                    let mut dy: Option<Vec<f32>> = None;
                    for l in (0..=last).rev() {
                        let c = &self.convs[l];
                        let (o, wl, bl) = offsets[l];
                        let input = if l == 0 { xs } else { Input::F32(&acts[l - 1]) };
                        let y: &[f32] = if l == last { ys } else { &acts[l] };
                        let dy_l: &[f32] = dy.as_deref().unwrap_or(dys);
                        let need = GradMask {
                            dx: l > 0 || need_x,
                            dw: need_p,
                            db: need_p,
                        };
                        let grads = c.backward(input, &ps[o..o + wl], y, dy_l, need)?;
                        if let Some(dp) = dparams.as_mut() {
                            if let (Some(dw), Some(db)) = (grads.dw, grads.db) {
                                dp[o..o + wl].copy_from_slice(&dw);
                                dp[o + wl..o + wl + bl].copy_from_slice(&db);
                            }
                        }
                        dy = grads.dx;
                    }
                    Ok(dy)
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

/// `(offset, weight length, bias length)` of each layer in a packed
/// parameter vector `[w0, b0, w1, b1, …]`, from each layer's
/// `(weight length, bias length)` (shared with the transposed chain).
pub(super) fn packed_offsets(
    lens: impl Iterator<Item = (usize, usize)>,
) -> Vec<(usize, usize, usize)> {
    let mut off = 0;
    lens.map(|(wl, bl)| {
        let o = (off, wl, bl);
        off += wl + bl;
        o
    })
    .collect()
}

/// Runs `f` on the contiguous f32 CPU data of `t`.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    super::conv_op::with_cpu_f32(t, "conv_chain operand", f)
}
