//! The fused `softmax_HW(q ⊙ k) ⊙ v` op (`rlatte_nn::softmax_product`):
//! central finite differences of its own backward (f64, fused path), and
//! agreement with the composed reference in f32, for all three input
//! combinations the R-LAtte variants use.

use candle_core::{DType, Device, Tensor, Var};
use rlatte_nn::gradcheck::check_gradients;
use rlatte_nn::{reference_softmax_product, softmax_product};

mod common;
use common::randn;

const SHAPE: (usize, usize, usize, usize) = (2, 3, 4, 5);

/// (has k, has v): full, Hadamard before the softmax, Hadamard after.
const KINDS: [(bool, bool); 3] = [(true, true), (true, false), (false, true)];

fn vars(dtype: DType, seed: u64) -> [Var; 3] {
    let dev = Device::Cpu;
    let mk = |i: u64| {
        // deterministic, varied data without an RNG dependency
        let n = SHAPE.0 * SHAPE.1 * SHAPE.2 * SHAPE.3;
        let v: Vec<f64> = (0..n)
            .map(|j| (((j as u64 * 7919 + (seed + i) * 104729) % 1000) as f64 / 250.0) - 2.0)
            .collect();
        let t = Tensor::from_vec(v, SHAPE, &dev)
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        Var::from_tensor(&t).unwrap()
    };
    [mk(1), mk(2), mk(3)]
}

fn apply(
    f: fn(&Tensor, Option<&Tensor>, Option<&Tensor>) -> candle_core::Result<Tensor>,
    v: &[Var; 3],
    (has_k, has_v): (bool, bool),
) -> candle_core::Result<Tensor> {
    f(
        v[0].as_tensor(),
        has_k.then(|| v[1].as_tensor()),
        has_v.then(|| v[2].as_tensor()),
    )
}

#[test]
fn fused_backward_matches_finite_differences_f64() {
    for (i, kind) in KINDS.into_iter().enumerate() {
        let v = vars(DType::F64, 5);
        let r = randn(211 + i as u64, 0f64, 1.0, SHAPE, &Device::Cpu);
        let used: Vec<Var> = [true, kind.0, kind.1]
            .iter()
            .zip(v.iter())
            .filter(|(u, _)| **u)
            .map(|(_, v)| v.clone())
            .collect();
        let rep = check_gradients(
            &used,
            || apply(softmax_product, &v, kind)?.mul(&r)?.sum_all(),
            1e-6,
            200,
        )
        .unwrap();
        assert!(rep.max_abs_grad > 1e-3, "{kind:?}: vacuous check {rep:?}");
        assert!(rep.max_rel_err < 1e-6, "{kind:?}: {rep:?}");
    }
}

#[test]
fn fused_matches_reference_in_f32() {
    for (i, kind) in KINDS.into_iter().enumerate() {
        let v = vars(DType::F32, 9);
        let r = randn(221 + i as u64, 0f32, 1.0, SHAPE, &Device::Cpu);
        let run = |f| {
            let y = apply(f, &v, kind).unwrap();
            let g = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            let grads: Vec<Option<Tensor>> =
                v.iter().map(|x| g.get(x.as_tensor()).cloned()).collect();
            (y, grads)
        };
        let (yf, gf) = run(softmax_product);
        let (yr, gr) = run(reference_softmax_product);
        let err = |a: &Tensor, b: &Tensor| -> f32 {
            let d = (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let s = b
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            d / s.max(1e-20)
        };
        assert!(err(&yf, &yr) < 1e-5, "{kind:?}: forward");
        for (i, (a, b)) in gf.iter().zip(&gr).enumerate() {
            match (a, b) {
                (Some(a), Some(b)) => assert!(err(a, b) < 1e-5, "{kind:?}: grad {i}"),
                (None, None) => {}
                _ => panic!("{kind:?}: gradient {i} present on one path only"),
            }
        }
        // the softmax part: without v, every (sample, channel) row sums to 1
        if !kind.1 {
            let s = yf
                .sum((2, 3))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert!(s.iter().all(|x| (x - 1.0).abs() < 1e-5), "{s:?}");
        }
    }
}

#[test]
fn detached_inputs_and_bad_shapes() {
    let v = vars(DType::F32, 3);
    let q = v[0].as_tensor().detach();
    let k = v[1].as_tensor().detach();
    let y = softmax_product(&q, Some(&k), None).unwrap();
    assert!(
        !y.track_op(),
        "a product of detached inputs records no backward"
    );
    let bad = Tensor::zeros((2, 3, 4, 6), DType::F32, &Device::Cpu).unwrap();
    let e = softmax_product(&q, Some(&bad), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shapes differ"), "{e}");
}
