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
pub fn orthogonal_from_gaussian(
    rows: usize,
    cols: usize,
    gaussian: &[f64],
    gain: f64,
) -> Result<Vec<f64>> {
    if rows == 0 || cols == 0 {
        return Err(NnError::config(
            "shape",
            format!("orthogonal init of an empty {rows}x{cols} matrix"),
        ));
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
                .map(|i| {
                    if tall {
                        gaussian[i * cols + j]
                    } else {
                        gaussian[j * cols + i]
                    }
                })
                .collect()
        })
        .collect();
    // Right-looking modified Gram–Schmidt: normalise q_j, then remove it from
    // every later vector (in parallel).
    for j in 0..m {
        let (done, rest) = vecs.split_at_mut(j + 1);
        let qj = &mut done[j];
        let norm = qj.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm.is_nan() || norm <= 1e-12 {
            return Err(NnError::config(
                "gaussian",
                "rank-deficient matrix in orthogonal init",
            ));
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
pub fn orthogonal(
    vb: &VarBuilder,
    rows: usize,
    cols: usize,
    name: &str,
    gain: f64,
) -> Result<Tensor> {
    if vb.contains_tensor(name) {
        return Ok(vb.get((rows, cols), name)?);
    }
    let t = vb.get_with_hints(
        (rows, cols),
        name,
        Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        },
    )?;
    let g: Vec<f64> = t
        .flatten_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_vec1()?;
    let w = orthogonal_from_gaussian(rows, cols, &g, gain)?;
    let w = Tensor::from_vec(w, (rows, cols), t.device())?.to_dtype(t.dtype())?;
    t.slice_set(&w, 0, 0)?;
    Ok(t)
}

/// Get or create the conv kernel `name` of shape `[out, in, k, k]` with the
/// delta-orthogonal init: every tap zero except the centre one, which is an
/// orthogonal `[out, in]` matrix × `gain` (RAD uses the ReLU gain √2).
pub fn delta_orthogonal(
    vb: &VarBuilder,
    out_c: usize,
    in_c: usize,
    k: usize,
    name: &str,
    gain: f64,
) -> Result<Tensor> {
    let shape = (out_c, in_c, k, k);
    if vb.contains_tensor(name) {
        return Ok(vb.get(shape, name)?);
    }
    if k == 0 {
        return Err(NnError::config("kernel", "kernel size must be at least 1"));
    }
    let t = vb.get_with_hints(
        shape,
        name,
        Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        },
    )?;
    let mid = k / 2;
    // Gaussian entries of the centre tap.
    let centre = t
        .narrow(2, mid, 1)?
        .narrow(3, mid, 1)?
        .squeeze(D::Minus1)?
        .squeeze(D::Minus1)?;
    let g: Vec<f64> = centre
        .flatten_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_vec1()?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamGroup;
    use candle_core::{DType, Device};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn gaussian(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
    }

    /// max |M Mᵀ − g² I| for the smaller side of a row-major rows×cols matrix.
    fn orth_err(w: &[f64], rows: usize, cols: usize, gain: f64) -> f64 {
        let mut worst: f64 = 0.0;
        if rows <= cols {
            for a in 0..rows {
                for b in 0..rows {
                    let d: f64 = (0..cols).map(|j| w[a * cols + j] * w[b * cols + j]).sum();
                    let e = if a == b { gain * gain } else { 0.0 };
                    worst = worst.max((d - e).abs());
                }
            }
        } else {
            for a in 0..cols {
                for b in 0..cols {
                    let d: f64 = (0..rows).map(|i| w[i * cols + a] * w[i * cols + b]).sum();
                    let e = if a == b { gain * gain } else { 0.0 };
                    worst = worst.max((d - e).abs());
                }
            }
        }
        worst
    }

    #[test]
    fn orthogonal_is_orthogonal_in_every_orientation() {
        for &(r, c) in &[(50, 200), (200, 50), (64, 64), (1, 7), (7, 1)] {
            let w = orthogonal_from_gaussian(r, c, &gaussian(r * c, 3), 1.0).unwrap();
            let e = orth_err(&w, r, c, 1.0);
            assert!(e < 1e-10, "{r}x{c}: error {e}");
        }
        let w = orthogonal_from_gaussian(30, 20, &gaussian(600, 4), RELU_GAIN).unwrap();
        assert!(orth_err(&w, 30, 20, RELU_GAIN) < 1e-10);
    }

    #[test]
    fn orthogonal_is_the_sign_corrected_qr() {
        // With R's diagonal positive, the first column of Q is the first
        // Gaussian column normalised, with the same sign.
        let (r, c) = (6, 4);
        let g = gaussian(r * c, 9);
        let q = orthogonal_from_gaussian(r, c, &g, 1.0).unwrap();
        let norm: f64 = (0..r).map(|i| g[i * c] * g[i * c]).sum::<f64>().sqrt();
        for i in 0..r {
            assert!((q[i * c] - g[i * c] / norm).abs() < 1e-12);
        }
        // and Qᵀ G is upper triangular with a positive diagonal.
        for a in 0..c {
            for b in 0..c {
                let d: f64 = (0..r).map(|i| q[i * c + a] * g[i * c + b]).sum();
                if a > b {
                    assert!(d.abs() < 1e-12, "R[{a},{b}] = {d}");
                }
                if a == b {
                    assert!(d > 0.0);
                }
            }
        }
    }

    #[test]
    fn rejects_bad_input() {
        assert!(orthogonal_from_gaussian(0, 3, &[], 1.0).is_err());
        assert!(orthogonal_from_gaussian(2, 3, &[1.0; 5], 1.0).is_err());
        assert!(orthogonal_from_gaussian(2, 2, &[0.0; 4], 1.0).is_err());
    }

    #[test]
    fn seeded_tensor_init_is_orthogonal_and_reproducible() {
        let dev = Device::Cpu;
        let make = |seed: u64| {
            let g = ParamGroup::with_dtype(seed, DType::F64, &dev);
            let w = orthogonal(&g.vb().pp("layer"), 20, 30, "weight", 1.0).unwrap();
            (g, w.flatten_all().unwrap().to_vec1::<f64>().unwrap())
        };
        let (g1, a) = make(1);
        let (_, b) = make(1);
        let (_, c) = make(2);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(orth_err(&a, 20, 30, 1.0) < 1e-10);
        // The values were written into the group's variable itself.
        let stored = g1
            .get("layer.weight")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        assert_eq!(stored, a);
        // Asking again returns the existing tensor untouched.
        let again = orthogonal(&g1.vb().pp("layer"), 20, 30, "weight", 5.0).unwrap();
        assert_eq!(again.flatten_all().unwrap().to_vec1::<f64>().unwrap(), a);
    }

    #[test]
    fn init_does_not_depend_on_build_order() {
        let dev = Device::Cpu;
        let g1 = ParamGroup::new(7, &dev);
        let a1 = orthogonal(&g1.vb(), 8, 8, "a", 1.0).unwrap();
        let b1 = orthogonal(&g1.vb(), 8, 8, "b", 1.0).unwrap();
        let g2 = ParamGroup::new(7, &dev);
        let b2 = orthogonal(&g2.vb(), 8, 8, "b", 1.0).unwrap();
        let a2 = orthogonal(&g2.vb(), 8, 8, "a", 1.0).unwrap();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&a1), v(&a2));
        assert_eq!(v(&b1), v(&b2));
        assert_ne!(v(&a1), v(&b1));
    }

    #[test]
    fn delta_orthogonal_has_only_an_orthogonal_centre_tap() {
        let g = ParamGroup::with_dtype(5, DType::F64, &Device::Cpu);
        let (o, i, k) = (16, 9, 3);
        let w = delta_orthogonal(&g.vb(), o, i, k, "w", RELU_GAIN).unwrap();
        let v = w.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let mut centre = vec![0.0; o * i];
        for oo in 0..o {
            for ii in 0..i {
                for y in 0..k {
                    for x in 0..k {
                        let val = v[((oo * i + ii) * k + y) * k + x];
                        if y == 1 && x == 1 {
                            centre[oo * i + ii] = val;
                        } else {
                            assert_eq!(val, 0.0);
                        }
                    }
                }
            }
        }
        assert!(orth_err(&centre, o, i, RELU_GAIN) < 1e-10);
        assert!(centre.iter().any(|x| x.abs() > 0.1));
    }
}
