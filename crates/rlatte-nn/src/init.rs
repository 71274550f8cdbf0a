//! RAD's initialisation: orthogonal matrices (blocked, vectorised modified
//! Gram–Schmidt on a seeded Gaussian matrix, sign-corrected like
//! `torch.nn.init.orthogonal_`),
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
/// It is blocked: panels of columns are orthonormalised by vectorised MGS and
/// their projections applied to the later columns with matrix products (the
/// same MGS coefficients, reached in a different order, so the result equals
/// plain MGS up to rounding). Work is split across rayon's threads at fixed
/// column boundaries, so the result does not depend on the number of threads;
/// it may differ in the last bits between CPUs with different vector units,
/// whose matrix-product kernels round differently.
///
/// Bad input (an empty shape, a length other than `rows * cols`, a
/// rank-deficient or non-finite matrix) is an error.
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
    // Tall orientation: m vectors of length n, n >= m, stored one after the
    // other. Wide: the vectors are the rows, already contiguous.
    let tall = rows >= cols;
    let (n, m) = if tall { (rows, cols) } else { (cols, rows) };
    let mut vecs = if tall {
        transpose(gaussian, rows, cols)
    } else {
        gaussian.to_vec()
    };
    mgs_in_place(&mut vecs, n, m, &PANELS)?;
    vecs.iter_mut().for_each(|x| *x *= gain);
    Ok(if tall {
        transpose(&vecs, cols, rows)
    } else {
        vecs
    })
}

/// The `cols × rows` transpose of the row-major `rows × cols` matrix `a`,
/// in tiles so both sides stay in cache.
fn transpose(a: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    const TILE: usize = 32;
    let mut out = vec![0.0; rows * cols];
    for i0 in (0..rows).step_by(TILE) {
        for j0 in (0..cols).step_by(TILE) {
            for i in i0..(i0 + TILE).min(rows) {
                for j in j0..(j0 + TILE).min(cols) {
                    out[j * rows + i] = a[i * cols + j];
                }
            }
        }
    }
    out
}

/// Panel widths of the blocked factorisation, outermost first: a panel of 64
/// columns is factorised (itself in panels of 8, each by plain MGS) and then
/// swept over all later columns at once with two matrix products.
const PANELS: [usize; 2] = [64, 8];

/// Later columns per rayon task when a panel is swept over them. Fixed, so
/// the split (hence every bit of the result) does not depend on the number
/// of threads.
const SWEEP_CHUNK: usize = 128;

/// The smallest sweep (in multiply–adds) worth splitting across threads.
const PAR_MIN_WORK: usize = 1 << 20;

/// Independent accumulators of [`dot_body`]: enough to fill the vector units and
/// hide the add latency. The summation order is fixed by the code (lane `l`
/// sums elements `l, l + LANES, …`, then a fixed pairwise tree), so every
/// instruction set gives the same bits.
const LANES: usize = 32;

/// `Σ aᵢ bᵢ` over equal-length slices, in the order described at [`LANES`].
#[inline(always)]
fn dot_body(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; LANES];
    let ca = a.chunks_exact(LANES);
    let cb = b.chunks_exact(LANES);
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    for (l, (x, y)) in ta.iter().zip(tb).enumerate() {
        acc[l] += x * y;
    }
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
}

/// Remove the (already normalised) columns of `panel` (each `n` long) from
/// `v` one after the other, `v ← v − (q_j·v) q_j` in column order: modified
/// Gram–Schmidt.
#[inline(always)]
fn project_out_body(panel: &[f64], n: usize, v: &mut [f64]) {
    for q in panel.chunks_exact(n) {
        let r = dot_body(q, v);
        for (x, y) in v.iter_mut().zip(q) {
            *x -= r * y;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn project_out_avx512(panel: &[f64], n: usize, v: &mut [f64]) {
    project_out_body(panel, n, v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn project_out_avx2(panel: &[f64], n: usize, v: &mut [f64]) {
    project_out_body(panel, n, v)
}

/// [`project_out_body`] compiled for the widest vector unit of the current
/// instruction-set level ([`crate::kernels::cpu_isa`]; the arithmetic, hence
/// the result, is the same for all of them).
fn project_out(panel: &[f64], n: usize, v: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::kernels::CpuIsa;
        // the level never exceeds what the CPU has
        match crate::kernels::vector_isa() {
            // SAFETY: the CPU supports AVX-512F (the level says so).
            CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { project_out_avx512(panel, n, v) },
            // SAFETY: the CPU supports AVX2 and FMA (the level says so).
            CpuIsa::Avx2 => return unsafe { project_out_avx2(panel, n, v) },
            CpuIsa::Portable => {}
        }
    }
    project_out_body(panel, n, v)
}

/// A read-only matrix operand: element `(r, c)` is `data[r * rs + c * cs]`.
struct Strided<'a> {
    data: &'a [f64],
    rs: usize,
    cs: usize,
}

/// `dst ← dst − lhs·rhs` (`subtract`) or `dst ← lhs·rhs`, all `f64`, with
/// `dst` of `rows × cols` at strides (`dst_rs`, `dst_cs`) and `lhs` of
/// `rows × inner`, `rhs` of `inner × cols`.
#[allow(clippy::too_many_arguments)]
fn gemm_f64(
    dst: &mut [f64],
    dst_rs: usize,
    dst_cs: usize,
    rows: usize,
    cols: usize,
    inner: usize,
    lhs: Strided<'_>,
    rhs: Strided<'_>,
    subtract: bool,
) {
    let last = |rs: usize, cs: usize, r: usize, c: usize| (r - 1) * rs + (c - 1) * cs;
    assert!(
        rows > 0 && cols > 0 && inner > 0,
        "orthogonal init: empty product"
    );
    assert!(last(dst_rs, dst_cs, rows, cols) < dst.len());
    assert!(last(lhs.rs, lhs.cs, rows, inner) < lhs.data.len());
    assert!(last(rhs.rs, rhs.cs, inner, cols) < rhs.data.len());
    // SAFETY: every element the product reads or writes lies inside its
    // slice (the last index of each operand was checked just above); `dst`
    // is a unique borrow, so it aliases neither operand.
    unsafe {
        gemm::gemm(
            rows,
            cols,
            inner,
            dst.as_mut_ptr(),
            dst_cs as isize,
            dst_rs as isize,
            subtract,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            if subtract { -1.0 } else { 1.0 },
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Apply the MGS projections of the `b` orthonormalised columns `panel` to
/// the `p` columns `rest` (each `n` long), with matrix products: `W = QᵀV`,
/// then `S = (I + L)⁻¹ W` with `L` the strictly lower part of `QᵀQ` (`gram`,
/// `b × b` row-major) — the coefficients MGS's sequential projections produce
/// — and `V ← V − Q S`. In exact arithmetic this is MGS; in floating point it
/// differs by rounding only.
fn sweep(panel: &[f64], n: usize, b: usize, gram: &[f64], rest: &mut [f64]) {
    let p = rest.len() / n;
    let mut w = vec![0.0; b * p];
    gemm_f64(
        &mut w,
        p,
        1,
        b,
        p,
        n,
        Strided {
            data: panel,
            rs: n,
            cs: 1,
        },
        Strided {
            data: rest,
            rs: 1,
            cs: n,
        },
        false,
    );
    // Forward substitution, one row of S (all p columns) at a time.
    for i in 1..b {
        let (done, cur) = w.split_at_mut(i * p);
        for (k, row) in done.chunks_exact(p).enumerate() {
            let g = gram[i * b + k];
            for (c, r) in cur[..p].iter_mut().zip(row) {
                *c -= g * r;
            }
        }
    }
    gemm_f64(
        rest,
        1,
        n,
        n,
        p,
        b,
        Strided {
            data: panel,
            rs: 1,
            cs: n,
        },
        Strided {
            data: &w,
            rs: p,
            cs: 1,
        },
        true,
    );
}

/// Orthonormalise the `m` columns (each `n` long, stored one after the other
/// in `cols`) in place by modified Gram–Schmidt, blocked by `panels` (see
/// [`PANELS`]): each panel is orthonormalised (recursively with the next
/// width, plain MGS at the last level), then its projections are applied to
/// all later columns by [`sweep`], split by column across rayon's threads.
fn mgs_in_place(cols: &mut [f64], n: usize, m: usize, panels: &[usize]) -> Result<()> {
    let width = panels.first().copied().unwrap_or(1);
    let mut j0 = 0;
    while j0 < m {
        let j1 = (j0 + width).min(m);
        let b = j1 - j0;
        let (done, rest) = cols.split_at_mut(j1 * n);
        let panel = &mut done[j0 * n..];
        if panels.len() > 1 && b > panels[1] {
            mgs_in_place(panel, n, b, &panels[1..])?;
        } else {
            for j in 0..b {
                let (prev, cur) = panel.split_at_mut(j * n);
                let qj = &mut cur[..n];
                project_out(prev, n, qj);
                let norm = dot_body(qj, qj).sqrt();
                if !norm.is_finite() || norm <= 1e-12 {
                    return Err(NnError::config(
                        "gaussian",
                        "rank-deficient matrix in orthogonal init",
                    ));
                }
                qj.iter_mut().for_each(|x| *x /= norm);
            }
        }
        let panel: &[f64] = panel;
        let later = m - j1;
        if later > 0 {
            let mut gram = vec![0.0; b * b];
            for i in 0..b {
                for k in 0..i {
                    gram[i * b + k] =
                        dot_body(&panel[i * n..(i + 1) * n], &panel[k * n..(k + 1) * n]);
                }
            }
            if later * n * b >= PAR_MIN_WORK && rayon::current_num_threads() > 1 {
                rest.par_chunks_mut(SWEEP_CHUNK * n)
                    .for_each(|chunk| sweep(panel, n, b, &gram, chunk));
            } else {
                rest.chunks_mut(SWEEP_CHUNK * n)
                    .for_each(|chunk| sweep(panel, n, b, &gram, chunk));
            }
        }
        j0 = j1;
    }
    Ok(())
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

/// How a layer's weight is initialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum WeightInit {
    /// RAD's: orthogonal (linear layers) or delta-orthogonal (convolutions),
    /// times the layer's gain.
    #[default]
    Orthogonal,
    /// Glorot (Xavier) uniform on `±√(6 / (fan_in + fan_out))`, with the
    /// receptive field counted in both fans: the Keras default that Dreamer's
    /// reference implementation relies on. The layer's gain is not used.
    GlorotUniform,
}

/// Get or create the tensor `name` of shape `shape` with Glorot-uniform values
/// on `±√(6 / (fan_in + fan_out))` (seeded per name when `vb` comes from a
/// [`crate::ParamGroup`]).
pub fn glorot_uniform(
    vb: &VarBuilder,
    shape: &[usize],
    fan_in: usize,
    fan_out: usize,
    name: &str,
) -> Result<Tensor> {
    if vb.contains_tensor(name) {
        return Ok(vb.get(shape, name)?);
    }
    if fan_in + fan_out == 0 || shape.contains(&0) {
        return Err(NnError::config(
            "shape",
            format!("Glorot init of an empty tensor {shape:?}"),
        ));
    }
    let limit = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Ok(vb.get_with_hints(
        shape,
        name,
        Init::Uniform {
            lo: -limit,
            up: limit,
        },
    )?)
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
