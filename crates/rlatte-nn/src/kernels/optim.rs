//! Fused optimiser steps on contiguous f32 buffers: one Adam step and one
//! Polyak (soft target) update, each a single pass over the parameters.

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
pub fn adam_step(param: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32], h: &AdamStep) -> Result<(), LengthMismatch> {
    let n = param.len();
    if grad.len() != n || m.len() != n || v.len() != n {
        return Err(LengthMismatch { kernel: "adam_step", lens: vec![n, grad.len(), m.len(), v.len()] });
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
        return Err(LengthMismatch { kernel: "polyak", lens: vec![target.len(), source.len()] });
    }
    let body = |t: &mut [f32], s: &[f32]| {
        for (t, &s) in t.iter_mut().zip(s) {
            *t += tau * (s - *t);
        }
    };
    if target.len() <= CHUNK {
        body(target, source);
    } else {
        target.par_chunks_mut(CHUNK).zip(source.par_chunks(CHUNK)).for_each(|(t, s)| body(t, s));
    }
    Ok(())
}
