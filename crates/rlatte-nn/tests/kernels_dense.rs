//! The dense op behind `Linear` on the CPU (`rlatte_nn::kernels::linear`):
//! forward and every gradient against candle's own matmul on random shapes
//! (batch 1 to 4 take the dot-product path, a long inner dimension the
//! split-K path, the rest one GEMM), with and without bias, detached inputs
//! getting no gradient, and central finite differences; the fused
//! `linear_elu` against `elu` of `linear`, bit for bit.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rlatte_nn::gradcheck::check_gradients;
use rlatte_nn::kernels::{elu, linear, linear_elu, Kernels};

mod common;
use common::{randn, rel_err};

fn reference(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    let y = x.matmul(&w.t().unwrap()).unwrap();
    match b {
        Some(b) => y.broadcast_add(b).unwrap(),
        None => y,
    }
}

fn var(shape: &[usize], rng: &mut rand::rngs::StdRng) -> Var {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
    Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
}

#[test]
fn matches_candle_matmul_forward_and_gradients_on_random_shapes() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    // (m, k, n): dot path, split-K path (k ≥ 8·max(m, n)), one GEMM of
    // either orientation
    let mut shapes = vec![
        (1, 3000, 50),
        (2, 777, 5),
        (4, 1, 3),
        (128, 3200, 50),
        (3, 5, 7),
        // one GEMM with many outputs (the MLP layers: the forward runs as
        // (w · xᵀ)ᵀ), and a weight gradient split into column blocks
        // (n < 128 with a long k)
        (128, 1024, 256),
        (9, 56, 1000),
        (128, 4000, 100),
        // many rows (Dreamer's states): x · wᵀ as it is, at and past the
        // switch
        (512, 230, 400),
        (1201, 33, 7),
    ];
    for _ in 0..20 {
        let m = [1, 2, 3, 4, 5, 9, 33, 128][rng.gen_range(0..8)];
        shapes.push((m, rng.gen_range(1..2500), rng.gen_range(1..70)));
    }
    for (i, (m, k, n)) in shapes.into_iter().enumerate() {
        for bias in [true, false] {
            let x = var(&[m, k], &mut rng);
            let w = var(&[n, k], &mut rng);
            let b = var(&[n], &mut rng);
            let seed = 1000 + 2 * i as u64 + u64::from(bias);
            let r = randn(seed, 0f32, 1.0, (m, n), &Device::Cpu);
            let bt = bias.then(|| b.as_tensor());
            let yf = linear(x.as_tensor(), w.as_tensor(), bt, Kernels::Fast).unwrap();
            let yr = reference(x.as_tensor(), w.as_tensor(), bt);
            let what = format!("m {m} k {k} n {n} bias {bias}");
            // `Kernels::Reference` is candle's matmul: the reference itself
            let yk = linear(x.as_tensor(), w.as_tensor(), bt, Kernels::Reference).unwrap();
            assert!(rel_err(&yk, &yr) < 1e-6, "{what}: Kernels::Reference");
            assert!(
                rel_err(&yf, &yr) < 1e-5,
                "{what}: forward {}",
                rel_err(&yf, &yr)
            );
            let gf = yf.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = yr.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                match (gf.get(v.as_tensor()), gr.get(v.as_tensor())) {
                    (Some(a), Some(c)) => {
                        assert!(rel_err(a, c) < 1e-4, "{what}: d{name} {}", rel_err(a, c))
                    }
                    (None, None) => assert!(!bias && name == "b", "{what}: no d{name}"),
                    _ => panic!("{what}: d{name} on one path only"),
                }
            }
        }
    }
}

#[test]
fn detached_input_gets_no_gradient_and_bad_shapes_are_errors() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let x = var(&[6, 40], &mut rng);
    let w = var(&[3, 40], &mut rng);
    let y = linear(&x.as_tensor().detach(), w.as_tensor(), None, Kernels::Fast).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(x.as_tensor()).is_none());
    assert!(g.get(w.as_tensor()).is_some());
    let bad = var(&[3, 41], &mut rng);
    let e = linear(x.as_tensor(), bad.as_tensor(), None, Kernels::Fast)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shapes do not fit"), "{e}");
}

#[test]
fn gradients_match_finite_differences() {
    // y is linear in each operand, so central differences are exact up to f32
    // rounding: a wrong gradient factor shows up as an O(1) relative error
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    for (i, (m, k, n)) in [(2, 300, 4), (9, 20, 5), (6, 400, 3)]
        .into_iter()
        .enumerate()
    {
        let vars = [
            var(&[m, k], &mut rng),
            var(&[n, k], &mut rng),
            var(&[n], &mut rng),
        ];
        let r = randn(251 + i as u64, 0f32, 1.0, (m, n), &Device::Cpu);
        let rep = check_gradients(
            &vars,
            || {
                linear(
                    vars[0].as_tensor(),
                    vars[1].as_tensor(),
                    Some(vars[2].as_tensor()),
                    Kernels::Fast,
                )?
                .mul(&r)?
                .sum_all()
            },
            1e-2,
            60,
        )
        .unwrap();
        assert!(rep.max_abs_grad > 1e-2, "vacuous: {rep:?}");
        assert!(rep.max_rel_err < 2e-2, "({m}, {k}, {n}): {rep:?}");
        assert_eq!(vars[0].dtype(), DType::F32);
    }
}

#[test]
fn fused_elu_equals_elu_of_the_dense_op_bit_for_bit() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(17);
    let bits = |t: &Tensor| -> Vec<u32> {
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v.iter().map(|x| x.to_bits()).collect()
    };
    // the dot path, split-K, both GEMM orientations, and a large output
    // (several parallel chunks of the epilogues, a short last one)
    for (m, k, n) in [
        (1, 300, 40),
        (3, 2000, 20),
        (64, 230, 400),
        (600, 230, 400),
        (513, 17, 129),
    ] {
        let x = var(&[m, k], &mut rng);
        let w = var(&[n, k], &mut rng);
        let b = var(&[n], &mut rng);
        let r = randn(m as u64 + n as u64, 0f32, 1.0, (m, n), &Device::Cpu);
        for kernels in [Kernels::Fast, Kernels::Reference] {
            let (xt, wt, bt) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
            let fused = linear_elu(xt, wt, Some(bt), kernels).unwrap();
            let apart = elu(&linear(xt, wt, Some(bt), kernels).unwrap()).unwrap();
            let what = format!("({m}, {k}, {n}) {kernels:?}");
            assert_eq!(bits(&fused), bits(&apart), "{what}: forward");
            let v = fused.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(v.iter().any(|&y| y < 0.0) && v.iter().any(|&y| y > 0.0));
            let gf = fused
                .mul(&r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let ga = apart
                .mul(&r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                let (a, c) = (
                    gf.get(v.as_tensor()).unwrap(),
                    ga.get(v.as_tensor()).unwrap(),
                );
                assert_eq!(bits(a), bits(c), "{what}: d{name}");
            }
        }
    }
}
