//! Convolution forward and backward on raw f32 slices (NCHW, contiguous):
//! per-sample im2col + one sgemm per sample, bias and ReLU fused into the
//! output pass, rayon over the batch, per-thread partial sums for the weight
//! and bias gradients. A 1×1 stride-1 unpadded convolution skips im2col (the
//! input already is the patch matrix). Where a sample has few output
//! positions (Dreamer's encoder: 14×14, 6×6, 2×2), the patches of several
//! samples sit side by side in one matrix, so each sgemm gets at least
//! [`GROUP_COLUMNS`] columns instead of a handful.

use std::cell::RefCell;

use gemm::Parallelism;
use rayon::prelude::*;

use super::im2col::{col2im, col2im_ld, im2col, im2col_ld, ConvGeom};
use super::isa::CpuIsa;
use super::sgemm::{sgemm, MatRef};

thread_local! {
    /// Scratch buffers of this thread (im2col patches, masked gradients),
    /// kept between calls so the large buffers are neither re-allocated nor
    /// re-zeroed for every layer and batch.
    static SCRATCH: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// A scratch buffer of `len` elements from this thread's pool. Its contents
/// are arbitrary: callers overwrite every element before reading it.
fn take_scratch(len: usize) -> Vec<f32> {
    let mut v = SCRATCH.with(|s| s.borrow_mut().pop()).unwrap_or_default();
    v.truncate(len);
    v.resize(len, 0.0);
    v
}

/// Return a buffer from [`take_scratch`] to this thread's pool.
fn put_scratch(v: Vec<f32>) {
    if v.capacity() > 0 {
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            if s.len() < 4 {
                s.push(v);
            }
        });
    }
}

/// Gradients produced by [`backward`]; `None` where not requested.
pub(crate) struct ConvGrads {
    pub dx: Option<Vec<f32>>,
    pub dw: Option<Vec<f32>>,
    pub db: Option<Vec<f32>>,
}

/// Which gradients [`backward`] computes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GradMask {
    pub dx: bool,
    pub dw: bool,
    pub db: bool,
}

/// How to split a batch: samples per rayon task, and the parallelism handed to
/// each sgemm (all threads inside the GEMM when the batch is a single sample).
fn split(batch: usize) -> (usize, Parallelism) {
    let threads = rayon::current_num_threads().max(1);
    if batch <= 1 || threads == 1 {
        let par = if threads > 1 {
            Parallelism::Rayon(threads)
        } else {
            Parallelism::None
        };
        (batch.max(1), par)
    } else {
        // a few tasks per thread so a core slowed by other work is balanced out
        let tasks = (4 * threads).min(batch);
        (batch.div_ceil(tasks), Parallelism::None)
    }
}

/// Output positions (GEMM columns) below which the im2col path puts several
/// samples into one sgemm: a product with 4 or 36 columns runs at a small
/// fraction of the machine's speed.
pub(crate) const GROUP_COLUMNS: usize = 512;

/// Samples per sgemm on the im2col path, for tasks of `per` samples: 1 (one
/// product per sample, the layout every other kernel here shares) unless a
/// sample has fewer than [`GROUP_COLUMNS`] output positions.
fn group_size(g: &ConvGeom, per: usize) -> usize {
    let ohw = g.out_hw();
    if g.is_pointwise() || ohw == 0 || ohw >= GROUP_COLUMNS {
        1
    } else {
        (GROUP_COLUMNS / ohw).clamp(1, per.max(1))
    }
}

/// The level to give [`forward`] and [`backward`] for a conv op built at
/// `isa` with (`direct`) or without the direct kernels: they use the level
/// only to pick the direct kernels, so without them it is the portable one.
pub(crate) fn fp32_level(isa: CpuIsa, direct: bool) -> CpuIsa {
    if direct {
        isa
    } else {
        CpuIsa::Portable
    }
}

/// `relu?(conv(x, w) + b)` for a whole batch; returns `[batch, c_out, oh, ow]`.
/// The direct kernels of `isa` take the geometries they support.
pub(crate) fn forward(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if super::direct::supports(g, isa) {
        if let Some(y) = super::direct::forward(isa, g, x, w, b, relu) {
            return y;
        }
    }
    let (in_len, out_len, ohw, kdim) = (g.in_len(), g.out_len(), g.out_hw(), g.kdim());
    let mut y = super::par_filled(g.batch * out_len, 0.0f32);
    if y.is_empty() {
        return y;
    }
    let (per, par) = split(g.batch);
    let wm = MatRef::row_major(w, g.c_out, kdim);
    let group = group_size(g, per);
    if group > 1 {
        y.par_chunks_mut(per * out_len)
            .zip(x.par_chunks(per * in_len))
            .for_each(|(ys, xs)| {
                let mut col = take_scratch(kdim * group * ohw);
                let mut prod = take_scratch(g.c_out * group * ohw);
                for (yg, xg) in ys
                    .chunks_mut(group * out_len)
                    .zip(xs.chunks(group * in_len))
                {
                    let cols = (xg.len() / in_len) * ohw;
                    for (j, x_b) in xg.chunks(in_len).enumerate() {
                        im2col_ld(g, x_b, &mut col[j * ohw..], cols);
                    }
                    let rhs = MatRef::row_major(&col[..kdim * cols], kdim, cols);
                    sgemm(&mut prod[..g.c_out * cols], wm, rhs, false, par);
                    for (j, y_b) in yg.chunks_mut(out_len).enumerate() {
                        for (c, (row, &bc)) in y_b.chunks_mut(ohw).zip(b).enumerate() {
                            let src = &prod[c * cols + j * ohw..c * cols + (j + 1) * ohw];
                            if relu {
                                row.iter_mut()
                                    .zip(src)
                                    .for_each(|(v, &p)| *v = (p + bc).max(0.0));
                            } else {
                                row.iter_mut().zip(src).for_each(|(v, &p)| *v = p + bc);
                            }
                        }
                    }
                }
                put_scratch(col);
                put_scratch(prod);
            });
        return y;
    }
    y.par_chunks_mut(per * out_len)
        .zip(x.par_chunks(per * in_len))
        .for_each(|(ys, xs)| {
            let mut col = if g.is_pointwise() {
                Vec::new()
            } else {
                take_scratch(kdim * ohw)
            };
            for (y_b, x_b) in ys.chunks_mut(out_len).zip(xs.chunks(in_len)) {
                let rhs = if g.is_pointwise() {
                    MatRef::row_major(x_b, kdim, ohw)
                } else {
                    im2col(g, x_b, &mut col);
                    MatRef::row_major(&col, kdim, ohw)
                };
                sgemm(y_b, wm, rhs, false, par);
                for (row, &bc) in y_b.chunks_mut(ohw).zip(b) {
                    if relu {
                        row.iter_mut().for_each(|v| *v = (*v + bc).max(0.0));
                    } else {
                        row.iter_mut().for_each(|v| *v += bc);
                    }
                }
            }
            put_scratch(col);
        });
    y
}

/// Gradients of `relu?(conv(x, w) + b)` given its output `y` and the output
/// gradient `dy`. With ReLU the gradient passes where `y > 0`. The direct
/// kernels of `isa` take the geometries they support.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    #[cfg(target_arch = "x86_64")]
    if super::direct::supports(g, isa) {
        if g.stride == 1 || !need.dx {
            if let Some(grads) = super::direct::backward(isa, g, x, w, y, dy, relu, need) {
                return grads;
            }
        } else {
            // stride 2 with an input gradient: the weight and bias gradients
            // from the direct kernels (the same values as without one), the
            // input gradient from im2col + col2im
            let weights_only = GradMask { dx: false, ..need };
            if let Some(mut grads) =
                super::direct::backward(isa, g, x, w, y, dy, relu, weights_only)
            {
                let dx_only = GradMask {
                    dx: true,
                    dw: false,
                    db: false,
                };
                grads.dx = im2col_backward(g, x, w, y, dy, relu, dx_only).dx;
                return grads;
            }
        }
    }
    im2col_backward(g, x, w, y, dy, relu, need)
}

/// [`backward`] with im2col + sgemm + col2im (any geometry).
fn im2col_backward(
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    let (in_len, out_len, ohw, kdim) = (g.in_len(), g.out_len(), g.out_hw(), g.kdim());
    let (per, par) = split(g.batch);
    let wt = MatRef::row_major(w, g.c_out, kdim).t();
    let dw_len = if need.dw { g.c_out * kdim } else { 0 };
    let db_len = if need.db { g.c_out } else { 0 };
    let group = group_size(g, per);
    if group > 1 {
        return grouped_backward(g, x, w, y, dy, relu, need, group);
    }

    // Processes samples [first, first + n) and returns (dw, db) partial sums.
    let work = |first: usize, dx_chunk: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let n = per.min(g.batch - first);
        let mut dw = vec![0.0f32; dw_len];
        let mut db = vec![0.0f32; db_len];
        let mut gbuf = if relu {
            take_scratch(out_len)
        } else {
            Vec::new()
        };
        let mut col = if need.dw && !g.is_pointwise() {
            take_scratch(kdim * ohw)
        } else {
            Vec::new()
        };
        let mut dcol = if need.dx && !g.is_pointwise() {
            take_scratch(kdim * ohw)
        } else {
            Vec::new()
        };
        let mut dx_iter = dx_chunk.map(|d| d.chunks_mut(in_len));
        for s in first..first + n {
            let dy_b = &dy[s * out_len..(s + 1) * out_len];
            let gs: &[f32] = if relu {
                let y_b = &y[s * out_len..(s + 1) * out_len];
                for ((o, &d), &v) in gbuf.iter_mut().zip(dy_b).zip(y_b) {
                    *o = if v > 0.0 { d } else { 0.0 };
                }
                &gbuf
            } else {
                dy_b
            };
            if need.db {
                for (acc, row) in db.iter_mut().zip(gs.chunks(ohw)) {
                    *acc += sum_f32(row);
                }
            }
            let gm = MatRef::row_major(gs, g.c_out, ohw);
            if need.dw {
                let x_b = &x[s * in_len..(s + 1) * in_len];
                let colm = if g.is_pointwise() {
                    MatRef::row_major(x_b, kdim, ohw)
                } else {
                    im2col(g, x_b, &mut col);
                    MatRef::row_major(&col, kdim, ohw)
                };
                sgemm(&mut dw, gm, colm.t(), true, par);
            }
            if let Some(dx_b) = dx_iter.as_mut().and_then(|it| it.next()) {
                if g.is_pointwise() {
                    sgemm(dx_b, wt, gm, false, par);
                } else {
                    sgemm(&mut dcol, wt, gm, false, par);
                    col2im(g, &dcol, dx_b);
                }
            }
        }
        put_scratch(gbuf);
        put_scratch(col);
        put_scratch(dcol);
        (dw, db)
    };

    let mut dx = need.dx.then(|| super::par_filled(g.batch * in_len, 0.0f32));
    let partials = per_task(g.batch, per, in_len, dx.as_deref_mut(), work);
    let (dw, db) = sum_partials(&partials, need, dw_len, db_len);
    ConvGrads { dx, dw, db }
}

/// [`im2col_backward`] with `group` samples per sgemm (see [`group_size`]):
/// the masked output gradients and the patches of a group side by side.
#[allow(clippy::too_many_arguments)]
fn grouped_backward(
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
    group: usize,
) -> ConvGrads {
    let (in_len, out_len, ohw, kdim) = (g.in_len(), g.out_len(), g.out_hw(), g.kdim());
    let (per, par) = split(g.batch);
    let wt = MatRef::row_major(w, g.c_out, kdim).t();
    let dw_len = if need.dw { g.c_out * kdim } else { 0 };
    let db_len = if need.db { g.c_out } else { 0 };
    let work = |first: usize, dx_chunk: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let end = first + per.min(g.batch - first);
        let mut dw = vec![0.0f32; dw_len];
        let mut db = vec![0.0f32; db_len];
        let mut gm = take_scratch(g.c_out * group * ohw);
        let mut col = if need.dw {
            take_scratch(kdim * group * ohw)
        } else {
            Vec::new()
        };
        let mut dcol = if need.dx {
            take_scratch(kdim * group * ohw)
        } else {
            Vec::new()
        };
        let mut dx_groups = dx_chunk.map(|d| d.chunks_mut(group * in_len));
        let mut s0 = first;
        while s0 < end {
            let gn = group.min(end - s0);
            let cols = gn * ohw;
            for j in 0..gn {
                let s = s0 + j;
                let (dy_b, y_b) = (
                    &dy[s * out_len..(s + 1) * out_len],
                    &y[s * out_len..(s + 1) * out_len],
                );
                for c in 0..g.c_out {
                    let dst = &mut gm[c * cols + j * ohw..c * cols + (j + 1) * ohw];
                    let src = &dy_b[c * ohw..(c + 1) * ohw];
                    if relu {
                        let out = &y_b[c * ohw..(c + 1) * ohw];
                        for ((o, &d), &v) in dst.iter_mut().zip(src).zip(out) {
                            *o = if v > 0.0 { d } else { 0.0 };
                        }
                    } else {
                        dst.copy_from_slice(src);
                    }
                }
            }
            let gmat = MatRef::row_major(&gm[..g.c_out * cols], g.c_out, cols);
            if need.db {
                for (acc, row) in db.iter_mut().zip(gm[..g.c_out * cols].chunks(cols)) {
                    *acc += sum_f32(row);
                }
            }
            if need.dw {
                for j in 0..gn {
                    let s = s0 + j;
                    im2col_ld(
                        g,
                        &x[s * in_len..(s + 1) * in_len],
                        &mut col[j * ohw..],
                        cols,
                    );
                }
                let colm = MatRef::row_major(&col[..kdim * cols], kdim, cols);
                sgemm(&mut dw, gmat, colm.t(), true, par);
            }
            if let Some(dx_g) = dx_groups.as_mut().and_then(|it| it.next()) {
                sgemm(&mut dcol[..kdim * cols], wt, gmat, false, par);
                for (j, dx_b) in dx_g.chunks_mut(in_len).enumerate() {
                    col2im_ld(g, &dcol[j * ohw..], dx_b, cols);
                }
            }
            s0 += gn;
        }
        put_scratch(gm);
        put_scratch(col);
        put_scratch(dcol);
        (dw, db)
    };
    let mut dx = need.dx.then(|| super::par_filled(g.batch * in_len, 0.0f32));
    let partials = per_task(g.batch, per, in_len, dx.as_deref_mut(), work);
    let (dw, db) = sum_partials(&partials, need, dw_len, db_len);
    ConvGrads { dx, dw, db }
}

/// Runs `work(first sample, its rows of dx)` for every task of `per`
/// samples, in parallel, and collects the results in task order. `dx` (when
/// given) holds `in_len` values per sample (`f32`, or unfilled
/// `MaybeUninit<f32>` for kernels that write every element).
pub(crate) fn per_task<R: Send, T: Send>(
    batch: usize,
    per: usize,
    in_len: usize,
    dx: Option<&mut [T]>,
    work: impl Fn(usize, Option<&mut [T]>) -> R + Sync + Send,
) -> Vec<R> {
    match dx {
        Some(dx) if !dx.is_empty() => dx
            .par_chunks_mut(per * in_len)
            .enumerate()
            .map(|(i, d)| work(i * per, Some(d)))
            .collect(),
        _ => (0..batch.div_ceil(per))
            .into_par_iter()
            .map(|i| work(i * per, None))
            .collect(),
    }
}

/// The weight and bias gradients: the per-task partial sums `(dw, db)` added
/// up (`None` where not requested).
pub(crate) fn sum_partials(
    partials: &[(Vec<f32>, Vec<f32>)],
    need: GradMask,
    dw_len: usize,
    db_len: usize,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let mut dw = need.dw.then(|| vec![0.0f32; dw_len]);
    let mut db = need.db.then(|| vec![0.0f32; db_len]);
    for (pw, pb) in partials {
        if let Some(dw) = dw.as_mut() {
            dw.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
        }
        if let Some(db) = db.as_mut() {
            db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
        }
    }
    (dw, db)
}

/// Sum of a slice with 16 independent partial sums (vectorises; a plain
/// `iter().sum()` is a serial dependency chain).
#[inline]
pub(crate) fn sum_f32(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let chunks = v.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += *x;
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}
