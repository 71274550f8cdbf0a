//! Fused per-channel scaled residual `x + σ ⊙ y` (R-LAtte's adaptive scaling,
//! `x = x_f + σ ⊙ x̂_f`) for maps `[B, C, H, W]` and a scale `σ: [C]`.
//!
//! Composed from candle's ops this is a broadcast multiply and an add, and
//! the backward of the broadcast reduces `g ⊙ y` over the batch and the
//! positions with candle's strided reduction, which runs on one thread and
//! was the most expensive step of the whole R-LAtte trunk backward, more
//! than a 3×3 convolution's (docs/benchmarks.md). [`scaled_residual`]
//! does the forward in one pass and the backward in one pass per input,
//! `gσ[c] = Σ_{b,i} g ⊙ y` as per-row dot products. On the CPU with f32 or
//! f64 tensors it runs a candle custom op; elsewhere it falls back to
//! [`reference_scaled_residual`], so results agree on every device.

use candle_core::{CpuStorage, CustomOp3, DType, Error, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use crate::spatial_attention::{slice, Real};

/// `x + σ ⊙ y` with `σ: [C]` broadcast over the batch and the positions of
/// `x, y: [B, C, H, W]`. Differentiable with respect to `x`, `y` and `σ`.
pub fn scaled_residual(x: &Tensor, y: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    if y.dims() != x.dims() || scale.dims() != [c] {
        return Err(Error::Msg(format!(
            "scaled_residual: shapes differ: x {:?}, y {:?}, scale {:?} (want [{c}])",
            x.dims(),
            y.dims(),
            scale.dims()
        )));
    }
    let fused = x.device().is_cpu()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && y.dtype() == x.dtype()
        && scale.dtype() == x.dtype();
    if !fused {
        return reference_scaled_residual(x, y, scale);
    }
    x.contiguous()?.apply_op3(
        &y.contiguous()?,
        &scale.contiguous()?,
        ScaledResidual { c, n: h * w },
    )
}

/// [`scaled_residual`] from candle's own ops (the fallback, and the reference
/// the fused op is tested against).
pub fn reference_scaled_residual(x: &Tensor, y: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let c = scale.dim(0)?;
    x + y.broadcast_mul(&scale.reshape((1, c, 1, 1))?)?
}

/// The custom op: `c` channels of `n` positions per sample.
#[derive(Debug, Clone, Copy)]
struct ScaledResidual {
    c: usize,
    n: usize,
}

/// `out[r, i] = a[r, i] + s[r mod c] · b[r, i]` over rows of `n`, written
/// by all threads straight into fresh memory (no zero-fill, no serial copy).
fn axpy_rows<T: Real>(c: usize, n: usize, a: Option<&[T]>, b: &[T], s: &[T]) -> Vec<T> {
    if n == 0 || b.is_empty() {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(b.len());
    out.spare_capacity_mut()
        .par_chunks_mut(n)
        .zip(b.par_chunks(n))
        .enumerate()
        .for_each(|(r, (o, b))| {
            let s = s[r % c];
            match a {
                Some(a) => {
                    o.iter_mut()
                        .zip(&a[r * n..(r + 1) * n])
                        .zip(b)
                        .for_each(|((o, &a), &b)| {
                            o.write(a + s * b);
                        })
                }
                None => o.iter_mut().zip(b).for_each(|(o, &b)| {
                    o.write(s * b);
                }),
            }
        });
    // SAFETY: the rows above cover all `b.len()` elements (n divides it)
    unsafe { out.set_len(b.len()) };
    out
}

fn forward<T: Real>(c: usize, n: usize, x: &[T], y: &[T], s: &[T]) -> Vec<T> {
    axpy_rows(c, n, Some(x), y, s)
}

/// `gy = g ⊙ σ` (when `want_gy`) and `gσ[c] = Σ g ⊙ y` (when `want_gs`).
fn backward<T: Real>(
    c: usize,
    n: usize,
    y: &[T],
    s: &[T],
    g: &[T],
    want_gy: bool,
    want_gs: bool,
) -> (Option<Vec<T>>, Option<Vec<T>>) {
    let gy = want_gy.then(|| axpy_rows(c, n, None, g, s));
    let gs = want_gs.then(|| {
        let dots: Vec<T> = g
            .par_chunks(n)
            .zip(y.par_chunks(n))
            .map(|(g, y)| g.iter().zip(y).fold(T::ZERO, |a, (&g, &y)| a + g * y))
            .collect();
        let mut gs = vec![T::ZERO; c];
        for (r, d) in dots.into_iter().enumerate() {
            gs[r % c] = gs[r % c] + d;
        }
        gs
    });
    (gy, gs)
}

impl CustomOp3 for ScaledResidual {
    fn name(&self) -> &'static str {
        "rlatte-scaled-residual"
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
        let shape = l1.shape().clone();
        if l2.shape() != &shape || l3.shape().elem_count() != self.c {
            return Err(Error::Msg("scaled_residual: operand shapes differ".into()));
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(forward(
                self.c,
                self.n,
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(forward(
                self.c,
                self.n,
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
            )),
            _ => return Err(Error::Msg("scaled_residual: f32 or f64 only".into())),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        y: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // d/dx is the output gradient itself: hand it on without a copy
        let gx = x.track_op().then(|| grad.clone());
        let (want_gy, want_gs) = (y.track_op(), scale.track_op());
        if !(want_gy || want_gs) {
            return Ok((gx, None, None));
        }
        let grad = grad.contiguous()?;
        let dev = x.device();
        let (ys, yl) = y.storage_and_layout();
        let (ss, sl) = scale.storage_and_layout();
        let (gs_, gl) = grad.storage_and_layout();
        let (Storage::Cpu(yc), Storage::Cpu(sc), Storage::Cpu(gc)) = (&*ys, &*ss, &*gs_) else {
            return Err(Error::Msg("scaled_residual: CPU only".into()));
        };
        macro_rules! run {
            ($t:ty) => {{
                let (gy, gs) = backward::<$t>(
                    self.c,
                    self.n,
                    slice(yc, yl)?,
                    slice(sc, sl)?,
                    slice(gc, gl)?,
                    want_gy,
                    want_gs,
                );
                (
                    gy.map(|v| Tensor::from_vec(v, y.shape(), dev))
                        .transpose()?,
                    gs.map(|v| Tensor::from_vec(v, self.c, dev)).transpose()?,
                )
            }};
        }
        let (gy, gs) = match x.dtype() {
            DType::F32 => run!(f32),
            DType::F64 => run!(f64),
            _ => return Err(Error::Msg("scaled_residual: f32 or f64 only".into())),
        };
        Ok((gx, gy, gs))
    }
}
