//! RAD's initialisation: orthogonal matrices (modified Gram–Schmidt on a seeded
//! Gaussian matrix, sign-corrected like `torch.nn.init.orthogonal_`),
//! delta-orthogonal conv kernels (centre tap orthogonal × gain, other taps zero)
//! and zero biases.
//!
//! The functions take a `VarBuilder` and a name. If the builder already holds
//! the tensor (a loaded checkpoint, a shared variable) it is returned as is.
//! Otherwise it is created with a Gaussian hint (seeded per name when the
//! builder comes from a [`crate::ParamGroup`], see [`crate::params`]) and the
//! orthogonalised values are written into its storage in place.

use candle_core::{Tensor, D};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

use crate::error::{NnError, Result};

/// The gain torch's `calculate_gain("relu")` returns: √2.
pub const RELU_GAIN: f64 = std::f64::consts::SQRT_2;

/// A `rows × cols` (row-major) matrix with orthonormal rows or columns
/// (whichever are fewer), times `gain`, computed from the Gaussian entries
/// `gaussian` (length `rows * cols`, row-major).
///
/// This is the QR decomposition of the tall orientation of the matrix with the
/// signs fixed so that R has a positive diagonal, i.e. what
/// `torch.nn.init.orthogonal_` computes from the same Gaussian matrix. The
/// factorisation is modified Gram–Schmidt in f64, which yields R > 0 directly.
pub fn orthogonal_from_gaussian(rows: usize, cols: usize, gaussian: &[f64], gain: f64) -> Result<Vec<f64>> {
    if rows == 0 || cols == 0 {
        return Err(NnError::config("shape", format!("orthogonal init of an empty {rows}x{cols} matrix")));
    }
    if gaussian.len() != rows * cols {
        return Err(NnError::Shape {
            what: "gaussian".into(),
            expected: format!("{} values", rows * cols),
            got: vec![gaussian.len()],
        });
    }
    // Tall orientation: m vectors of length n, n >= m.
    let tall = rows >= cols;
    let (n, m) = if tall { (rows, cols) } else { (cols, rows) };
    let mut vecs: Vec<Vec<f64>> = (0..m)
        .map(|j| {
            (0..n)
                .map(|i| if tall { gaussian[i * cols + j] } else { gaussian[j * cols + i] })
                .collect()
        })
        .collect();
    // Right-looking modified Gram–Schmidt: normalise q_j, then remove it from
    // every later vector (in parallel).
    for j in 0..m {
        let (done, rest) = vecs.split_at_mut(j + 1);
        let qj = &mut done[j];
        let norm = qj.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(norm > 1e-12) {
            return Err(NnError::config("gaussian", "rank-deficient matrix in orthogonal init"));
        }
        qj.iter_mut().for_each(|x| *x /= norm);
        let qj: &Vec<f64> = qj;
        rest.par_iter_mut().for_each(|v| {
            let r: f64 = v.iter().zip(qj.iter()).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(qj.iter()).for_each(|(a, b)| *a -= r * b);
        });
    }
    let mut out = vec![0.0; rows * cols];
    for (j, q) in vecs.iter().enumerate() {
        for (i, &x) in q.iter().enumerate() {
            let idx = if tall { i * cols + j } else { j * cols + i };
            out[idx] = gain * x;
        }
    }
    Ok(out)
}

/// Get or create the `[rows, cols]` tensor `name` with orthogonal values × `gain`.
pub fn orthogonal(vb: &VarBuilder, rows: usize, cols: usize, name: &str, gain: f64) -> Result<Tensor> {
    if vb.contains_tensor(name) {
        return Ok(vb.get((rows, cols), name)?);
    }
    let t = vb.get_with_hints((rows, cols), name, Init::Randn { mean: 0.0, stdev: 1.0 })?;
    let g: Vec<f64> = t.flatten_all()?.to_dtype(candle_core::DType::F64)?.to_vec1()?;
    let w = orthogonal_from_gaussian(rows, cols, &g, gain)?;
    let w = Tensor::from_vec(w, (rows, cols), t.device())?.to_dtype(t.dtype())?;
    t.slice_set(&w, 0, 0)?;
    Ok(t)
}

/// Get or create the conv kernel `name` of shape `[out, in, k, k]` with the
/// delta-orthogonal init: every tap zero except the centre one, which is an
/// orthogonal `[out, in]` matrix × `gain` (RAD uses the ReLU gain √2).
pub fn delta_orthogonal(vb: &VarBuilder, out_c: usize, in_c: usize, k: usize, name: &str, gain: f64) -> Result<Tensor> {
    let shape = (out_c, in_c, k, k);
    if vb.contains_tensor(name) {
        return Ok(vb.get(shape, name)?);
    }
    if k == 0 {
        return Err(NnError::config("kernel", "kernel size must be at least 1"));
    }
    let t = vb.get_with_hints(shape, name, Init::Randn { mean: 0.0, stdev: 1.0 })?;
    let mid = k / 2;
    // Gaussian entries of the centre tap.
    let centre = t.narrow(2, mid, 1)?.narrow(3, mid, 1)?.squeeze(D::Minus1)?.squeeze(D::Minus1)?;
    let g: Vec<f64> = centre.flatten_all()?.to_dtype(candle_core::DType::F64)?.to_vec1()?;
    let q = orthogonal_from_gaussian(out_c, in_c, &g, gain)?;
    let mut full = vec![0.0f64; out_c * in_c * k * k];
    for o in 0..out_c {
        for i in 0..in_c {
            full[((o * in_c + i) * k + mid) * k + mid] = q[o * in_c + i];
        }
    }
    let w = Tensor::from_vec(full, shape, t.device())?.to_dtype(t.dtype())?;
    t.slice_set(&w, 0, 0)?;
    Ok(t)
}

/// Get or create the tensor `name` filled with zeros (biases).
pub fn zeros(vb: &VarBuilder, shape: &[usize], name: &str) -> Result<Tensor> {
    Ok(vb.get_with_hints(shape, name, Init::Const(0.0))?)
}

/// Get or create the tensor `name` filled with `value` (LayerNorm scale, σ).
pub fn constant(vb: &VarBuilder, shape: &[usize], name: &str, value: f64) -> Result<Tensor> {
    Ok(vb.get_with_hints(shape, name, Init::Const(value))?)
}
