//! [`dense`]: the fully connected layer `y = x · wᵀ + b` on the CPU (f32) as a
//! candle custom op, for [`crate::Linear`].
//!
//! Why not candle's `matmul`: the encoder head is a 39,200 → 50 layer. At
//! batch 128 its output is only 128 × 50, too small for the `gemm` crate to
//! split across threads, so candle's product ran far below the CPU's peak
//! (docs/benchmarks.md); at batch 1
//! (acting) the GEMM packed the whole 7.8 MB weight for every call. And
//! candle's matmul backward always computes both operand gradients, so every
//! detached input (the actor's view of the trunk) still cost a 128 × 39,200
//! product plus its zero-filled accumulator. Here:
//! - forward with a long inner dimension is split along it across threads
//!   (per-thread partial products, then summed); otherwise one GEMM with the
//!   `gemm` crate's own threads, as `(w · xᵀ)ᵀ` for batches below
//!   [`DIRECT_ROWS`] (the crate packs the column-major `wᵀ` slowly) and as
//!   `x · wᵀ` from there on (the packing is shared by many rows, and the two
//!   transposes are not small any more: 2.5–3.5× faster at 2,500 rows);
//! - a batch of at most [`DOT_ROWS`] rows runs as plain dot products over the
//!   weight rows (no packing), in parallel over the outputs;
//! - the backward computes only the gradients whose operand tracks one;
//! - [`dense_elu`] applies ELU to the result in the same op (one graph node
//!   and one pass fewer than a dense op followed by [`super::elu`]), its
//!   backward reading ELU's derivative from the output.

use candle_core::{CpuStorage, CustomOp3, Error, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use super::conv_op::with_cpu_f32;
use super::sgemm::{sgemm, sgemm_into, sgemm_into_column_blocks, MatRef};
use super::CpuIsa;

/// Batches up to this many rows use dot products instead of a GEMM.
pub(crate) const DOT_ROWS: usize = 4;

/// Batches of at least this many rows take `x · wᵀ` as it is; smaller ones
/// compute `(w · xᵀ)ᵀ` (see [`Dense::forward`]).
pub(crate) const DIRECT_ROWS: usize = 512;

/// `x · wᵀ + b` for `x: [m, k]`, `w: [n, k]`, `b: [n]` (all f32, CPU),
/// differentiable with respect to all three.
pub(crate) fn dense(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    dense_op(x, w, b, false)
}

/// `elu(x · wᵀ + b)` as one op, otherwise as [`dense`]. The same values as
/// [`super::elu`] of [`dense`]'s output, and the same gradients.
pub(crate) fn dense_elu(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    dense_op(x, w, b, true)
}

fn dense_op(x: &Tensor, w: &Tensor, b: &Tensor, elu: bool) -> Result<Tensor> {
    let (m, k) = x.dims2()?;
    let (n, kw) = w.dims2()?;
    if k != kw || b.dims() != [n] {
        return Err(Error::Msg(format!(
            "dense: shapes do not fit: x {:?}, w {:?}, b {:?}",
            x.dims(),
            w.dims(),
            b.dims()
        )));
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Dense { m, k, n, elu })
}

/// The custom op: `[m, k] · [n, k]ᵀ + [n]`, then ELU if `elu`.
#[derive(Debug, Clone, Copy)]
struct Dense {
    m: usize,
    k: usize,
    n: usize,
    elu: bool,
}

/// Elements per rayon task of the ELU epilogue.
const CHUNK: usize = 1 << 15;

/// Dot product with 16 independent partial sums (vectorises).
#[inline(always)]
fn dot_body(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
    dot_body(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    dot_body(a, b)
}

/// [`dot_body`] compiled for the current instruction-set level (the
/// baseline build only vectorises it with SSE).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    dot_at(super::vector_isa(), a, b)
}

/// [`dot`] at `isa` (lowered to what the CPU has).
fn dot_at(isa: CpuIsa, a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match isa.min(super::detected_cpu_isa()) {
        // SAFETY (both): the CPU has the features (the level is lowered to
        // the detected one above)
        CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { dot_avx512(a, b) },
        CpuIsa::Avx2 => return unsafe { dot_avx2(a, b) },
        CpuIsa::Portable => {}
    }
    let _ = isa;
    dot_body(a, b)
}

impl Dense {
    fn forward(&self, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
        let mut y = self.affine(x, w, b);
        if self.elu {
            y.par_chunks_mut(CHUNK)
                .for_each(super::fast_exp::elu_in_place);
        }
        y
    }

    /// `x · wᵀ + b`.
    fn affine(&self, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
        let Dense { m, k, n, .. } = *self;
        let threads = rayon::current_num_threads().max(1);
        if m <= DOT_ROWS {
            let mut y = vec![0.0f32; m * n];
            y.par_chunks_mut(1).enumerate().for_each(|(idx, out)| {
                let (i, j) = (idx / n, idx % n);
                out[0] = b[j] + dot(&x[i * k..(i + 1) * k], &w[j * k..(j + 1) * k]);
            });
            return y;
        }
        let lhs = MatRef::row_major(x, m, k);
        let rhs = MatRef::row_major(w, n, k).t();
        // split the inner dimension when the output is small next to it
        let split = threads > 1 && k >= 8 * m.max(n);
        let mut y = if split {
            let chunk = k.div_ceil(threads).next_multiple_of(16);
            let partials: Vec<Vec<f32>> = (0..k.div_ceil(chunk))
                .into_par_iter()
                .map(|t| {
                    let (k0, k1) = (t * chunk, ((t + 1) * chunk).min(k));
                    let mut part = vec![0.0f32; m * n];
                    sgemm(
                        &mut part,
                        sub_cols(lhs, k0, k1),
                        sub_rows(rhs, k0, k1),
                        false,
                        Parallelism::None,
                    );
                    part
                })
                .collect();
            let mut y = partials[0].clone();
            for p in &partials[1..] {
                y.iter_mut().zip(p).for_each(|(a, b)| *a += b);
            }
            y
        } else if m >= DIRECT_ROWS {
            // many rows (Dreamer's 2,500 states): the right operand's packing
            // is shared by all of them, and transposing `[m, ·]` twice is not
            // small any more
            let mut y = vec![0.0f32; m * n];
            sgemm(&mut y, lhs, rhs, false, par(threads));
            y
        } else {
            // `x · wᵀ` with `w` row-major is a column-major right operand,
            // which the `gemm` crate packs slowly (docs/benchmarks.md, at
            // 128 × 1024 × 1024); `(w · xᵀ)ᵀ` has both operands
            // row-major, and the two transposes of the small `[m, ·]`
            // matrices cost little.
            let xt = transposed(x, m, k);
            let mut yt = vec![0.0f32; n * m];
            sgemm(
                &mut yt,
                MatRef::row_major(w, n, k),
                MatRef::row_major(&xt, k, m),
                false,
                par(threads),
            );
            transposed(&yt, n, m)
        };
        y.par_chunks_mut(n)
            .for_each(|row| row.iter_mut().zip(b).for_each(|(y, b)| *y += b));
        y
    }
}

/// `a` (`rows × cols`, row-major) transposed, in 16 × 16 blocks.
fn transposed(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const B: usize = 16;
    let fill = |t: &mut [std::mem::MaybeUninit<f32>]| {
        for r0 in (0..rows).step_by(B) {
            for c0 in (0..cols).step_by(B) {
                for c in c0..(c0 + B).min(cols) {
                    for r in r0..(r0 + B).min(rows) {
                        t[c * rows + r].write(a[r * cols + c]);
                    }
                }
            }
        }
    };
    // SAFETY: the blocks cover every (row, column) once
    unsafe { super::written_by(rows * cols, f32::NAN, fill) }
}

fn par(threads: usize) -> Parallelism {
    if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
}

/// Columns `c0..c1` of `a`.
fn sub_cols(a: MatRef<'_>, c0: usize, c1: usize) -> MatRef<'_> {
    MatRef {
        data: &a.data[c0 * a.cs..],
        cols: c1 - c0,
        ..a
    }
}

/// Rows `r0..r1` of `a`.
fn sub_rows(a: MatRef<'_>, r0: usize, r1: usize) -> MatRef<'_> {
    MatRef {
        data: &a.data[r0 * a.rs..],
        rows: r1 - r0,
        ..a
    }
}

impl CustomOp3 for Dense {
    fn name(&self) -> &'static str {
        if self.elu {
            "rlatte-dense-elu"
        } else {
            "rlatte-dense"
        }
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
        let x = super::conv_op::f32_slice(s1, l1, "dense input")?;
        let w = super::conv_op::f32_slice(s2, l2, "dense weight")?;
        let b = super::conv_op::f32_slice(s3, l3, "dense bias")?;
        if x.len() != self.m * self.k || w.len() != self.n * self.k || b.len() != self.n {
            return Err(Error::Msg("dense: operand sizes do not match".into()));
        }
        Ok((
            CpuStorage::F32(self.forward(x, w, b)),
            Shape::from((self.m, self.n)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Dense { m, k, n, elu } = *self;
        let (need_dx, need_dw, need_db) = (x.track_op(), w.track_op(), b.track_op());
        if !(need_dx || need_dw || need_db) {
            return Ok((None, None, None));
        }
        let grad = grad.contiguous()?;
        let threads = rayon::current_num_threads().max(1);
        let dev = x.device();
        let (dx, dw, db) = with_cpu_f32(&grad, "dense output gradient", |g| {
            if g.len() != m * n {
                return Err(Error::Msg("dense: gradient size does not match".into()));
            }
            // through ELU first: `g · elu′`, with elu′ = 1 where the output
            // is positive and `eˣ = y + 1` elsewhere
            let through_elu;
            let g = if elu {
                through_elu = with_cpu_f32(&res.contiguous()?, "dense output", |y| {
                    if y.len() != m * n {
                        return Err(Error::Msg("dense: output size does not match".into()));
                    }
                    Ok(super::elu::grad_from_output(y, g))
                })?;
                &through_elu[..]
            } else {
                g
            };
            let gm = MatRef::row_major(g, m, n);
            // dx = g · w: [m, n] · [n, k]
            let dx = if need_dx {
                with_cpu_f32(w, "dense weight", |ws| {
                    let fill = |dx: &mut [std::mem::MaybeUninit<f32>]| {
                        sgemm_into(dx, gm, MatRef::row_major(ws, n, k), par(threads))
                    };
                    // SAFETY: the GEMM writes all m × k elements
                    Ok(Some(unsafe { super::written_by(m * k, f32::NAN, fill) }))
                })?
            } else {
                None
            };
            // dw = gᵀ · x: [n, m] · [m, k]
            let dw = if need_dw {
                with_cpu_f32(x, "dense input", |xs| {
                    let fill = |dw: &mut [std::mem::MaybeUninit<f32>]| {
                        let (lhs, rhs) = (gm.t(), MatRef::row_major(xs, m, k));
                        if threads > 1 && n < 128 && k >= 64 * threads {
                            // few output rows (the encoder head): split the
                            // columns across threads instead
                            sgemm_into_column_blocks(dw, lhs, rhs, threads)
                        } else {
                            sgemm_into(dw, lhs, rhs, par(threads))
                        }
                    };
                    // SAFETY: the GEMM writes all n × k elements
                    Ok(Some(unsafe { super::written_by(n * k, f32::NAN, fill) }))
                })?
            } else {
                None
            };
            let db = need_db.then(|| {
                let mut db = vec![0.0f32; n];
                for row in g.chunks_exact(n) {
                    db.iter_mut().zip(row).for_each(|(a, b)| *a += b);
                }
                db
            });
            Ok((dx, dw, db))
        })?;
        Ok((
            dx.map(|v| Tensor::from_vec(v, (m, k), dev)).transpose()?,
            dw.map(|v| Tensor::from_vec(v, (n, k), dev)).transpose()?,
            db.map(|v| Tensor::from_vec(v, n, dev)).transpose()?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::{dot_at, dot_body, CpuIsa};

    /// Every level's dot product is close to the f64 one (the lane order
    /// is the same, the instructions differ), including a level the CPU
    /// lacks, which runs as the one it has.
    #[test]
    fn dot_of_every_level_matches_f64() {
        for n in [0usize, 1, 15, 16, 17, 100, 39_200] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 7919) % 113) as f32 / 56.0 - 1.0)
                .collect();
            let b: Vec<f32> = (0..n)
                .map(|i| ((i * 104_729) % 97) as f32 / 48.0 - 1.0)
                .collect();
            let want: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            let norm: f64 = a
                .iter()
                .zip(&b)
                .map(|(&x, &y)| (x as f64 * y as f64).abs())
                .sum();
            for isa in CpuIsa::ALL {
                let got = dot_at(isa, &a, &b) as f64;
                assert!(
                    (got - want).abs() <= 1e-6 * norm.max(1.0),
                    "{isa} n = {n}: {got} vs {want}"
                );
            }
            assert_eq!(dot_at(CpuIsa::Portable, &a, &b), dot_body(&a, &b));
        }
    }
}
