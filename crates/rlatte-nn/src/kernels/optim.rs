//! Fused optimiser steps: one Adam step and one Polyak (soft target) update,
//! on raw f32 slices and, in place, on contiguous f32 CPU candle tensors.

use rayon::prelude::*;

/// Chunk length for splitting a buffer across threads (large enough that
/// small parameter tensors stay on one thread).
const CHUNK: usize = 1 << 15;

/// Hyper-parameters of one Adam step (bias corrections precomputed by the caller).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamStep {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Denominator epsilon (added after the square root, as in PyTorch).
    pub eps: f32,
    /// `1 - beta1^t` for the step number `t` (≥ 1).
    pub bias_correction1: f32,
    /// `1 - beta2^t` for the step number `t` (≥ 1).
    pub bias_correction2: f32,
}

/// Error from a fused kernel called with buffers of different lengths.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("fused kernel {kernel}: buffer lengths differ ({lens:?})")]
pub struct LengthMismatch {
    /// Which kernel.
    pub kernel: &'static str,
    /// The lengths it was given.
    pub lens: Vec<usize>,
}

/// One Adam step in place (PyTorch's `torch.optim.Adam`, no weight decay):
/// `m ← β1 m + (1-β1) g`, `v ← β2 v + (1-β2) g²`,
/// `p ← p − lr · (m / bc1) / (sqrt(v / bc2) + eps)`.
pub fn adam_step(
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    h: &AdamStep,
) -> Result<(), LengthMismatch> {
    let n = param.len();
    if grad.len() != n || m.len() != n || v.len() != n {
        return Err(LengthMismatch {
            kernel: "adam_step",
            lens: vec![n, grad.len(), m.len(), v.len()],
        });
    }
    let step_size = h.lr / h.bias_correction1;
    let inv_sqrt_bc2 = 1.0 / h.bias_correction2.sqrt();
    let (b1, b2, eps) = (h.beta1, h.beta2, h.eps);
    let body = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
        for i in 0..p.len() {
            let gi = g[i];
            let mi = b1 * m[i] + (1.0 - b1) * gi;
            let vi = b2 * v[i] + (1.0 - b2) * gi * gi;
            m[i] = mi;
            v[i] = vi;
            p[i] -= step_size * mi / (vi.sqrt() * inv_sqrt_bc2 + eps);
        }
    };
    if n <= CHUNK {
        body(param, grad, m, v);
    } else {
        param
            .par_chunks_mut(CHUNK)
            .zip(grad.par_chunks(CHUNK))
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| body(p, g, m, v));
    }
    Ok(())
}

/// Polyak averaging in place: `target ← (1 − tau) · target + tau · source`.
pub fn polyak(target: &mut [f32], source: &[f32], tau: f32) -> Result<(), LengthMismatch> {
    if target.len() != source.len() {
        return Err(LengthMismatch {
            kernel: "polyak",
            lens: vec![target.len(), source.len()],
        });
    }
    let body = |t: &mut [f32], s: &[f32]| {
        for (t, &s) in t.iter_mut().zip(s) {
            *t += tau * (s - *t);
        }
    };
    if target.len() <= CHUNK {
        body(target, source);
    } else {
        target
            .par_chunks_mut(CHUNK)
            .zip(source.par_chunks(CHUNK))
            .for_each(|(t, s)| body(t, s));
    }
    Ok(())
}

// ------------------------------------------------------------- on candle tensors

use candle_core::{CpuStorage, DType, InplaceOp2, InplaceOp3, Layout, Tensor};

fn cpu_f32_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> candle_core::Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => Err(candle_core::Error::Msg(
            "fused optimiser kernel: need a contiguous f32 CPU tensor".into(),
        )),
    }
}

fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => Err(candle_core::Error::Msg(
            "fused optimiser kernel: need a contiguous f32 CPU tensor".into(),
        )),
    }
}

fn lengths_err(e: LengthMismatch) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// `m ← β m + (1-β) g` (or with `g²`), in place on `m`.
struct Moment {
    beta: f32,
    square: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "rlatte-adam-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let m = cpu_f32_mut(s1, l1)?;
        let g = cpu_f32(s2, l2)?;
        if m.len() != g.len() {
            return Err(lengths_err(LengthMismatch {
                kernel: "adam moment",
                lens: vec![m.len(), g.len()],
            }));
        }
        let (b, one_b) = (self.beta, 1.0 - self.beta);
        let body = |m: &mut [f32], g: &[f32]| {
            if self.square {
                m.iter_mut()
                    .zip(g)
                    .for_each(|(m, &g)| *m = b * *m + one_b * g * g);
            } else {
                m.iter_mut()
                    .zip(g)
                    .for_each(|(m, &g)| *m = b * *m + one_b * g);
            }
        };
        if m.len() <= CHUNK {
            body(m, g);
        } else {
            m.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .for_each(|(m, g)| body(m, g));
        }
        Ok(())
    }
}

/// `p ← p − lr/bc1 · m / (√v / √bc2 + eps)`, in place on `p`.
struct AdamApply(AdamStep);

impl InplaceOp3 for AdamApply {
    fn name(&self) -> &'static str {
        "rlatte-adam-apply"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<()> {
        let p = cpu_f32_mut(s1, l1)?;
        let m = cpu_f32(s2, l2)?;
        let v = cpu_f32(s3, l3)?;
        if m.len() != p.len() || v.len() != p.len() {
            return Err(lengths_err(LengthMismatch {
                kernel: "adam apply",
                lens: vec![p.len(), m.len(), v.len()],
            }));
        }
        let h = self.0;
        let step_size = h.lr / h.bias_correction1;
        let inv_sqrt_bc2 = 1.0 / h.bias_correction2.sqrt();
        let body = |p: &mut [f32], m: &[f32], v: &[f32]| {
            for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
                *p -= step_size * m / (v.sqrt() * inv_sqrt_bc2 + h.eps);
            }
        };
        if p.len() <= CHUNK {
            body(p, m, v);
        } else {
            p.par_chunks_mut(CHUNK)
                .zip(m.par_chunks(CHUNK))
                .zip(v.par_chunks(CHUNK))
                .for_each(|((p, m), v)| body(p, m, v));
        }
        Ok(())
    }
}

/// `t ← t + τ (s − t)`, in place on `t`.
struct PolyakOp(f32);

impl InplaceOp2 for PolyakOp {
    fn name(&self) -> &'static str {
        "rlatte-polyak"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let t = cpu_f32_mut(s1, l1)?;
        let s = cpu_f32(s2, l2)?;
        polyak(t, s, self.0).map_err(lengths_err)
    }
}

/// Whether the fused in-place kernels apply: every tensor f32, contiguous, on
/// the CPU, all of one element count (that no two share storage is the
/// caller's promise: see [`adam_step_tensors`]).
fn fusable(ts: &[&Tensor]) -> bool {
    let n = ts[0].elem_count();
    ts.iter().all(|t| {
        t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous() && t.elem_count() == n
    })
}

/// One Adam step on candle tensors, in place: updates `m`, `v` and `param`
/// (typically a `Var`'s tensor) from `grad` in three fused passes with no
/// allocation. Returns `Ok(false)` and changes nothing when the tensors are not
/// all contiguous f32 CPU tensors of the same size (the caller then uses its
/// op-by-op path). `m`, `v` and `param` must not share storage with each other
/// or with `grad` (true for moments made with `zeros_like`).
pub fn adam_step_tensors(
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    h: &AdamStep,
) -> candle_core::Result<bool> {
    if !fusable(&[param, grad, m, v]) {
        return Ok(false);
    }
    m.inplace_op2(
        grad,
        &Moment {
            beta: h.beta1,
            square: false,
        },
    )?;
    v.inplace_op2(
        grad,
        &Moment {
            beta: h.beta2,
            square: true,
        },
    )?;
    param.inplace_op3(m, v, &AdamApply(*h))?;
    Ok(true)
}

/// Polyak averaging on candle tensors, in place on `target`:
/// `target ← (1 − tau) target + tau source`, one pass. Returns `Ok(false)` and
/// changes nothing when the tensors are not contiguous f32 CPU tensors of the
/// same size. `target` and `source` must not share storage.
pub fn polyak_tensors(target: &Tensor, source: &Tensor, tau: f32) -> candle_core::Result<bool> {
    if !fusable(&[target, source]) {
        return Ok(false);
    }
    target.inplace_op2(source, &PolyakOp(tau))?;
    Ok(true)
}
