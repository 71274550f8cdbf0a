//! Checks `init::orthogonal_from_gaussian` against a straightforward modified
//! Gram–Schmidt reference (kept here) on tall, wide, square, 1×n and n×1
//! shapes, checks QᵀQ = I and R's positive diagonal, and checks that the
//! result does not depend on the number of rayon threads.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rlatte_nn::init::orthogonal_from_gaussian;

fn gaussian(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
}

/// Textbook modified Gram–Schmidt on the tall orientation, one column at a
/// time, plain sequential sums: the behaviour the fast version must keep.
fn reference(rows: usize, cols: usize, g: &[f64], gain: f64) -> Vec<f64> {
    let tall = rows >= cols;
    let (n, m) = if tall { (rows, cols) } else { (cols, rows) };
    let at = |i: usize, j: usize| {
        if tall {
            g[i * cols + j]
        } else {
            g[j * cols + i]
        }
    };
    let mut v: Vec<Vec<f64>> = (0..m).map(|j| (0..n).map(|i| at(i, j)).collect()).collect();
    for j in 0..m {
        let norm = v[j].iter().map(|x| x * x).sum::<f64>().sqrt();
        v[j].iter_mut().for_each(|x| *x /= norm);
        let qj = v[j].clone();
        for vk in &mut v[j + 1..] {
            let r: f64 = qj.iter().zip(vk.iter()).map(|(q, x)| q * x).sum();
            for (x, q) in vk.iter_mut().zip(&qj) {
                *x -= r * q;
            }
        }
    }
    let mut out = vec![0.0; rows * cols];
    for (j, q) in v.iter().enumerate() {
        for (i, &x) in q.iter().enumerate() {
            let idx = if tall { i * cols + j } else { j * cols + i };
            out[idx] = gain * x;
        }
    }
    out
}

/// Column `j` (of the tall orientation) of a row-major rows×cols matrix.
fn tall_col(w: &[f64], rows: usize, cols: usize, j: usize) -> Vec<f64> {
    if rows >= cols {
        (0..rows).map(|i| w[i * cols + j]).collect()
    } else {
        w[j * cols..(j + 1) * cols].to_vec()
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

const SHAPES: &[(usize, usize)] = &[
    (300, 120), // tall, several panels of the wide side
    (120, 300), // wide
    (200, 200), // square
    (129, 70),  // sizes that are not multiples of any vector width
    (70, 129),
    (1, 50), // one row
    (50, 1), // one column
    (1, 1),
    (3, 2000), // long vectors
];

#[test]
fn matches_the_reference_and_is_orthogonal() {
    for (s, &(r, c)) in SHAPES.iter().enumerate() {
        for &gain in &[1.0, std::f64::consts::SQRT_2] {
            let g = gaussian(r * c, 10 + s as u64);
            let w = orthogonal_from_gaussian(r, c, &g, gain).unwrap();
            let want = reference(r, c, &g, gain);
            let diff = w
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(diff < 1e-10, "{r}x{c} gain {gain}: max diff {diff}");
            // QᵀQ = g² I on the tall orientation, and R = QᵀG/g is upper
            // triangular with a positive diagonal.
            let m = r.min(c);
            let q: Vec<Vec<f64>> = (0..m).map(|j| tall_col(&w, r, c, j)).collect();
            let a: Vec<Vec<f64>> = (0..m).map(|j| tall_col(&g, r, c, j)).collect();
            for i in 0..m {
                for j in 0..m {
                    let want = if i == j { gain * gain } else { 0.0 };
                    let e = (dot(&q[i], &q[j]) - want).abs();
                    assert!(e < 1e-10, "{r}x{c}: (QᵀQ)[{i},{j}] off by {e}");
                    let rij = dot(&q[i], &a[j]) / gain;
                    if i > j {
                        assert!(rij.abs() < 1e-9, "{r}x{c}: R[{i},{j}] = {rij}");
                    }
                    if i == j {
                        assert!(rij > 0.0, "{r}x{c}: R[{i},{i}] = {rij}");
                    }
                }
            }
        }
    }
}

#[test]
fn result_does_not_depend_on_the_thread_count() {
    // Large enough that the panel sweeps are split across threads.
    let (r, c) = (320, 300);
    let g = gaussian(r * c, 77);
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| orthogonal_from_gaussian(r, c, &g, 1.0).unwrap())
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    let want = reference(r, c, &g, 1.0);
    let diff = one
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(diff < 1e-10, "max diff {diff}");
}

#[test]
fn rejects_rank_deficient_input() {
    // Two equal columns of a tall matrix.
    let (r, c) = (10, 3);
    let mut g = gaussian(r * c, 5);
    for i in 0..r {
        g[i * c + 2] = g[i * c];
    }
    assert!(orthogonal_from_gaussian(r, c, &g, 1.0).is_err());
    // A zero row of a wide one.
    let mut g = gaussian(3 * 10, 6);
    g[10..20].iter_mut().for_each(|x| *x = 0.0);
    assert!(orthogonal_from_gaussian(3, 10, &g, 1.0).is_err());
    // NaN input.
    let mut g = gaussian(4 * 4, 7);
    g[5] = f64::NAN;
    assert!(orthogonal_from_gaussian(4, 4, &g, 1.0).is_err());
}
