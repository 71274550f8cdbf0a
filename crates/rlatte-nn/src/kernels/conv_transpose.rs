//! The CPU transposed convolution behind [`crate::ConvTranspose2d`]:
//! [`conv_transpose2d`], a candle custom op with backward, for contiguous
//! f32 tensors on the CPU (anything else runs candle's own
//! `conv_transpose2d`).
//!
//! A transposed convolution of `x: [B, I, H, W]` with `w: [I, O, K, K]` and
//! stride `s` is the input gradient of the convolution whose input is the
//! `[O, (H−1)s+K, (W−1)s+K]` output and whose kernel is `w` read as
//! `[I (out), O (in), K, K]`. So, per sample, with that convolution's
//! geometry `g` (`kdim = O·K·K`):
//!
//! - forward: `cols = wᵀ · x` (`[kdim, H·W]`), then `col2im(g, cols)`;
//! - input gradient: `w · im2col(g, dy)` (the convolution's forward);
//! - kernel gradient: `Σ_b x_b · im2col(g, dy_b)ᵀ`.
//!
//! The GEMMs are the `gemm` crate's; samples run in parallel over rayon. A
//! 1×1 input (the decoder's first layer) is one GEMM over the whole batch;
//! other small inputs (5×5, 13×13) put several samples side by side in one
//! GEMM, so it has at least `GROUP_COLUMNS` columns.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Error, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use super::conv_cpu::GROUP_COLUMNS;
use super::conv_op::{f32_slice, with_cpu_f32};
use super::im2col::{col2im, col2im_ld, im2col, im2col_ld, ConvGeom};
use super::sgemm::{sgemm, MatRef};

/// `x.conv_transpose2d(w, padding 0, output padding 0, stride, dilation 1)`.
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, stride: usize) -> Result<Tensor> {
    let fast = x.device().is_cpu()
        && x.dtype() == candle_core::DType::F32
        && w.dtype() == candle_core::DType::F32;
    if !fast {
        return x.conv_transpose2d(w, 0, 0, stride, 1);
    }
    x.contiguous()?
        .apply_op2(&w.contiguous()?, geometry(x, w, stride)?)
}

/// `relu?(conv_transpose2d(x, w, stride) + b)` with `b: [O]` added per output
/// channel: on contiguous f32 CPU tensors one op whose output pass adds the
/// bias and clamps, and whose backward masks the output gradient by the
/// output's sign, sums it per channel for `b`, and runs the transposed
/// convolution's backward on it; elsewhere the same in candle ops.
pub fn conv_transpose2d_bias(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    relu: bool,
) -> Result<Tensor> {
    let fast = x.device().is_cpu()
        && [x.dtype(), w.dtype(), b.dtype()]
            .iter()
            .all(|&d| d == candle_core::DType::F32);
    if !fast {
        let o = w.dim(1)?;
        let y = x
            .conv_transpose2d(w, 0, 0, stride, 1)?
            .broadcast_add(&b.reshape((1, o, 1, 1))?)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let inner = geometry(x, w, stride)?;
    if b.dims() != [inner.geom.c_in] {
        candle_core::bail!(
            "conv_transpose2d: bias {:?} for {} output channels",
            b.dims(),
            inner.geom.c_in
        );
    }
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        BiasedConvTranspose { inner, relu },
    )
}

/// The op of [`conv_transpose2d`] for `x` and `w` (checked shapes).
pub(super) fn geometry(x: &Tensor, w: &Tensor, stride: usize) -> Result<ConvTranspose> {
    geometry_of(x.dims4()?, w.dims4()?, stride)
}

/// [`geometry`] from the shapes `x: [B, I, H, W]` and `w: [I, O, K, K]`.
pub(super) fn geometry_of(
    x: (usize, usize, usize, usize),
    w: (usize, usize, usize, usize),
    stride: usize,
) -> Result<ConvTranspose> {
    let (b, i, h, wd) = x;
    let (wi, o, k, k2) = w;
    if wi != i || k != k2 {
        candle_core::bail!(
            "conv_transpose2d: input {:?} and kernel {:?} do not match",
            [b, i, h, wd],
            [wi, o, k, k2]
        );
    }
    let (oh, ow) = ((h.max(1) - 1) * stride + k, (wd.max(1) - 1) * stride + k);
    let geom = ConvGeom::new(b, o, oh, ow, i, k, stride, 0)
        .filter(|g| g.oh == h && g.ow == wd)
        .ok_or_else(|| Error::Msg("conv_transpose2d: invalid geometry".into()))?;
    Ok(ConvTranspose { geom })
}

/// [`ConvTranspose`] with the bias and (optionally) ReLU fused.
pub(super) struct BiasedConvTranspose {
    pub(super) inner: ConvTranspose,
    pub(super) relu: bool,
}

impl BiasedConvTranspose {
    /// `relu?(conv_transpose(x, w) + b)` on checked slices.
    pub(super) fn forward_slices(&self, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
        let g = &self.inner.geom;
        let mut y = self.inner.forward(x, w);
        let plane = g.h * g.w;
        let relu = self.relu;
        y.par_chunks_mut(g.in_len()).for_each(|yb| {
            for (row, &bc) in yb.chunks_mut(plane).zip(b) {
                if relu {
                    row.iter_mut().for_each(|v| *v = (*v + bc).max(0.0));
                } else {
                    row.iter_mut().for_each(|v| *v += bc);
                }
            }
        });
        y
    }

    /// `(dx, dw, db)` from the output `y` and its gradient `dy` (checked
    /// sizes), each only where asked.
    pub(super) fn backward_slices(
        &self,
        x: &[f32],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        need: (bool, bool, bool),
    ) -> BiasedGrads {
        let g = &self.inner.geom;
        let plane = g.h * g.w;
        let masked: Vec<f32>;
        let dy = if self.relu {
            masked = dy
                .par_iter()
                .zip(y)
                .map(|(&d, &y)| if y > 0.0 { d } else { 0.0 })
                .collect();
            &masked[..]
        } else {
            dy
        };
        let db = need.2.then(|| {
            let mut db = vec![0.0f32; g.c_in];
            for yb in dy.chunks(g.in_len()) {
                for (acc, row) in db.iter_mut().zip(yb.chunks(plane)) {
                    *acc += super::conv_cpu::sum_f32(row);
                }
            }
            db
        });
        let (dx, dw) = self.inner.backward(x, w, dy, need.0, need.1);
        (dx, dw, db)
    }
}

/// `(dx, dw, db)` of one biased transposed convolution.
pub(super) type BiasedGrads = (Option<Vec<f32>>, Option<Vec<f32>>, Option<Vec<f32>>);

impl CustomOp3 for BiasedConvTranspose {
    fn name(&self) -> &'static str {
        "rlatte-conv-transpose2d-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = &self.inner.geom;
        let (x, w) = (f32_slice(s1, l1, "input")?, f32_slice(s2, l2, "weight")?);
        let b = f32_slice(s3, l3, "bias")?;
        if x.len() != g.batch * g.c_out * g.out_hw()
            || w.len() != g.c_out * g.kdim()
            || b.len() != g.c_in
        {
            return Err(Error::Msg(
                "conv_transpose2d: operand sizes do not match the geometry".into(),
            ));
        }
        let y = self.forward_slices(x, w, b);
        Ok((CpuStorage::F32(y), Shape::from((g.batch, g.c_in, g.h, g.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = &self.inner.geom;
        let (need_dx, need_dw, need_db) = (x.track_op(), w.track_op(), b.track_op());
        if !(need_dx || need_dw || need_db) {
            return Ok((None, None, None));
        }
        let grad = grad.contiguous()?;
        let res = res.contiguous()?;
        let (dx, dw, db) = with_cpu_f32(x, "input", |xs| {
            with_cpu_f32(w, "weight", |ws| {
                with_cpu_f32(&res, "output", |ys| {
                    with_cpu_f32(&grad, "output gradient", |dys| {
                        if dys.len() != g.batch * g.in_len() || ys.len() != dys.len() {
                            return Err(Error::Msg(
                                "conv_transpose2d: gradient size does not match the output".into(),
                            ));
                        }
                        Ok(self.backward_slices(xs, ws, ys, dys, (need_dx, need_dw, need_db)))
                    })
                })
            })
        })?;
        let dev = x.device();
        let dx = dx
            .map(|v| Tensor::from_vec(v, (g.batch, g.c_out, g.oh, g.ow), dev))
            .transpose()?;
        let dw = dw
            .map(|v| Tensor::from_vec(v, (g.c_out, g.c_in, g.k, g.k), dev))
            .transpose()?;
        let db = db.map(|v| Tensor::from_vec(v, g.c_in, dev)).transpose()?;
        Ok((dx, dw, db))
    }
}

/// The op; `geom` is the adjoint convolution's (see the module docs).
pub(super) struct ConvTranspose {
    pub(super) geom: ConvGeom,
}

impl ConvTranspose {
    fn forward(&self, x: &[f32], w: &[f32]) -> Vec<f32> {
        let g = &self.geom;
        let (i, hw, kdim, out_len) = (g.c_out, g.out_hw(), g.kdim(), g.in_len());
        let mut y = vec![0.0f32; g.batch * out_len];
        let wt = MatRef::row_major(w, i, kdim).t(); // [kdim, I]
        if hw == 1 {
            // cols for every sample at once: [B, kdim] = x [B, I] · w [I, kdim]
            let mut cols = vec![0.0f32; g.batch * kdim];
            let xm = MatRef::row_major(x, g.batch, i);
            sgemm(
                &mut cols,
                xm,
                MatRef::row_major(w, i, kdim),
                false,
                Parallelism::Rayon(0),
            );
            y.par_chunks_mut(out_len)
                .zip(cols.par_chunks(kdim))
                .for_each(|(yb, cb)| col2im(g, cb, yb));
            return y;
        }
        let group = group_size(hw, g.batch);
        y.par_chunks_mut(group * out_len)
            .zip(x.par_chunks(group * i * hw))
            .for_each_init(
                || {
                    (
                        vec![0.0f32; i * group * hw],
                        vec![0.0f32; kdim * group * hw],
                    )
                },
                |(xg, cols), (yg, xs)| {
                    let n = xs.len() / (i * hw);
                    let ncols = n * hw;
                    let xm = gather(xs, i, hw, n, xg);
                    sgemm(&mut cols[..kdim * ncols], wt, xm, false, Parallelism::None);
                    for (j, yb) in yg.chunks_mut(out_len).enumerate() {
                        col2im_ld(g, &cols[j * hw..], yb, ncols);
                    }
                },
            );
        y
    }

    /// `(dx, dw)` for the output gradient `dy`.
    fn backward(
        &self,
        x: &[f32],
        w: &[f32],
        dy: &[f32],
        need_dx: bool,
        need_dw: bool,
    ) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
        let g = &self.geom;
        let (i, hw, kdim, out_len) = (g.c_out, g.out_hw(), g.kdim(), g.in_len());
        let wm = MatRef::row_major(w, i, kdim);
        if hw == 1 {
            let mut gcols = vec![0.0f32; g.batch * kdim];
            gcols
                .par_chunks_mut(kdim)
                .zip(dy.par_chunks(out_len))
                .for_each(|(c, d)| im2col(g, d, c));
            let gm = MatRef::row_major(&gcols, g.batch, kdim);
            let dx = need_dx.then(|| {
                let mut dx = vec![0.0f32; g.batch * i];
                sgemm(&mut dx, gm, wm.t(), false, Parallelism::Rayon(0));
                dx
            });
            let dw = need_dw.then(|| {
                let mut dw = vec![0.0f32; i * kdim];
                let xt = MatRef::row_major(x, g.batch, i).t();
                sgemm(&mut dw, xt, gm, false, Parallelism::Rayon(0));
                dw
            });
            return (dx, dw);
        }
        let mut dx = vec![0.0f32; if need_dx { g.batch * i * hw } else { 0 }];
        // Per rayon chunk of samples: its own kernel-gradient accumulator;
        // inside a chunk, groups of samples share each GEMM.
        let chunk = g
            .batch
            .div_ceil(rayon::current_num_threads().max(1) * 4)
            .max(1);
        let group = group_size(hw, chunk);
        let dx_chunks: Vec<&mut [f32]> = if need_dx {
            dx.chunks_mut(chunk * i * hw).collect()
        } else {
            Vec::new()
        };
        let work: Vec<(usize, Option<&mut [f32]>)> = if need_dx {
            dx_chunks
                .into_iter()
                .enumerate()
                .map(|(c, d)| (c, Some(d)))
                .collect()
        } else {
            (0..g.batch.div_ceil(chunk)).map(|c| (c, None)).collect()
        };
        let partial: Vec<Vec<f32>> = work
            .into_par_iter()
            .map(|(c, mut dxc)| {
                let mut gcols = vec![0.0f32; kdim * group * hw];
                let mut xg = vec![0.0f32; if need_dw { i * group * hw } else { 0 }];
                let mut dxg = vec![0.0f32; if need_dx { i * group * hw } else { 0 }];
                let mut dw = vec![0.0f32; if need_dw { i * kdim } else { 0 }];
                let (b0, b1) = (c * chunk, ((c + 1) * chunk).min(g.batch));
                let mut s0 = b0;
                while s0 < b1 {
                    let n = group.min(b1 - s0);
                    let ncols = n * hw;
                    for j in 0..n {
                        let s = s0 + j;
                        im2col_ld(
                            g,
                            &dy[s * out_len..(s + 1) * out_len],
                            &mut gcols[j * hw..],
                            ncols,
                        );
                    }
                    let gm = MatRef::row_major(&gcols[..kdim * ncols], kdim, ncols);
                    if let Some(d) = dxc.as_deref_mut() {
                        sgemm(&mut dxg[..i * ncols], wm, gm, false, Parallelism::None);
                        let j0 = s0 - b0;
                        scatter(&dxg, i, hw, n, &mut d[j0 * i * hw..(j0 + n) * i * hw]);
                    }
                    if need_dw {
                        let xs = &x[s0 * i * hw..(s0 + n) * i * hw];
                        let xm = gather(xs, i, hw, n, &mut xg);
                        sgemm(&mut dw, xm, gm.t(), true, Parallelism::None);
                    }
                    s0 += n;
                }
                dw
            })
            .collect();
        let dw = need_dw.then(|| {
            let mut dw = vec![0.0f32; i * kdim];
            for p in &partial {
                for (a, b) in dw.iter_mut().zip(p) {
                    *a += b;
                }
            }
            dw
        });
        (need_dx.then_some(dx), dw)
    }
}

/// Samples per GEMM for inputs of `hw` positions, in chunks of `per`.
fn group_size(hw: usize, per: usize) -> usize {
    if hw >= GROUP_COLUMNS {
        1
    } else {
        (GROUP_COLUMNS / hw.max(1)).clamp(1, per.max(1))
    }
}

/// `n` samples of `[rows, hw]` (contiguous, `xs`) as one `[rows, n·hw]`
/// matrix: `xs` itself for one sample, else copied side by side into `buf`.
fn gather<'a>(xs: &'a [f32], rows: usize, hw: usize, n: usize, buf: &'a mut [f32]) -> MatRef<'a> {
    if n == 1 {
        return MatRef::row_major(&xs[..rows * hw], rows, hw);
    }
    let ncols = n * hw;
    for (j, xb) in xs.chunks(rows * hw).take(n).enumerate() {
        for (r, src) in xb.chunks(hw).enumerate() {
            buf[r * ncols + j * hw..r * ncols + (j + 1) * hw].copy_from_slice(src);
        }
    }
    MatRef::row_major(&buf[..rows * ncols], rows, ncols)
}

/// The inverse of [`gather`]: a `[rows, n·hw]` matrix back to `n` samples of
/// `[rows, hw]` in `out`.
fn scatter(m: &[f32], rows: usize, hw: usize, n: usize, out: &mut [f32]) {
    let ncols = n * hw;
    for (j, ob) in out.chunks_mut(rows * hw).take(n).enumerate() {
        for (r, dst) in ob.chunks_mut(hw).enumerate() {
            dst.copy_from_slice(&m[r * ncols + j * hw..r * ncols + (j + 1) * hw]);
        }
    }
}

impl CustomOp2 for ConvTranspose {
    fn name(&self) -> &'static str {
        "rlatte-conv-transpose2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = &self.geom;
        let x = f32_slice(s1, l1, "input")?;
        let w = f32_slice(s2, l2, "weight")?;
        if x.len() != g.batch * g.c_out * g.out_hw() || w.len() != g.c_out * g.kdim() {
            return Err(Error::Msg(
                "conv_transpose2d: operand sizes do not match the geometry".into(),
            ));
        }
        Ok((
            CpuStorage::F32(self.forward(x, w)),
            Shape::from((g.batch, g.c_in, g.h, g.w)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = &self.geom;
        let (need_dx, need_dw) = (x.track_op(), w.track_op());
        if !(need_dx || need_dw) {
            return Ok((None, None));
        }
        let grad = grad.contiguous()?;
        let (dx, dw) = with_cpu_f32(x, "input", |xs| {
            with_cpu_f32(w, "weight", |ws| {
                with_cpu_f32(&grad, "output gradient", |dys| {
                    if dys.len() != g.batch * g.in_len() {
                        return Err(Error::Msg(
                            "conv_transpose2d: gradient size does not match the output".into(),
                        ));
                    }
                    Ok(self.backward(xs, ws, dys, need_dx, need_dw))
                })
            })
        })?;
        let dev = x.device();
        let dx = dx
            .map(|v| Tensor::from_vec(v, (g.batch, g.c_out, g.oh, g.ow), dev))
            .transpose()?;
        let dw = dw
            .map(|v| Tensor::from_vec(v, (g.c_out, g.c_in, g.k, g.k), dev))
            .transpose()?;
        Ok((dx, dw))
    }
}
