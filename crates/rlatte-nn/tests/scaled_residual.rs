//! The fused `x + σ ⊙ y` op (`rlatte_nn::scaled_residual`): central finite
//! differences of its own backward (f64), agreement with the composed
//! reference in f32 (forward and every gradient), detached inputs and bad
//! shapes.

use candle_core::{DType, Device, Tensor, Var};
use rlatte_nn::gradcheck::check_gradients;
use rlatte_nn::{reference_scaled_residual, scaled_residual};

mod common;
use common::{randn, rel_err};

const SHAPE: (usize, usize, usize, usize) = (3, 4, 5, 2);

fn data(n: usize, seed: u64, dtype: DType, shape: &[usize]) -> Var {
    let v: Vec<f64> = (0..n)
        .map(|j| (((j as u64 * 7919 + seed * 104729) % 1000) as f64 / 250.0) - 2.0)
        .collect();
    let t = Tensor::from_vec(v, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    Var::from_tensor(&t).unwrap()
}

fn vars(dtype: DType) -> [Var; 3] {
    let n = SHAPE.0 * SHAPE.1 * SHAPE.2 * SHAPE.3;
    let dims = [SHAPE.0, SHAPE.1, SHAPE.2, SHAPE.3];
    [
        data(n, 1, dtype, &dims),
        data(n, 2, dtype, &dims),
        data(SHAPE.1, 3, dtype, &[SHAPE.1]),
    ]
}

#[test]
fn fused_backward_matches_finite_differences_f64() {
    let v = vars(DType::F64);
    let r = randn(201, 0f64, 1.0, SHAPE, &Device::Cpu);
    let rep = check_gradients(
        &v,
        || {
            scaled_residual(v[0].as_tensor(), v[1].as_tensor(), v[2].as_tensor())?
                .mul(&r)?
                .sum_all()
        },
        1e-6,
        200,
    )
    .unwrap();
    assert!(rep.max_abs_grad > 1e-3, "vacuous check {rep:?}");
    assert!(rep.max_rel_err < 1e-6, "{rep:?}");
}

#[test]
fn fused_matches_reference_in_f32() {
    let v = vars(DType::F32);
    let r = randn(202, 0f32, 1.0, SHAPE, &Device::Cpu);
    let run = |f: fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>| {
        let y = f(v[0].as_tensor(), v[1].as_tensor(), v[2].as_tensor()).unwrap();
        let g = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
        let grads: Vec<Tensor> = v
            .iter()
            .map(|x| g.get(x.as_tensor()).cloned().expect("gradient"))
            .collect();
        (y, grads)
    };
    let (yf, gf) = run(scaled_residual);
    let (yr, gr) = run(reference_scaled_residual);
    assert!(rel_err(&yf, &yr) < 1e-6, "forward");
    for (i, (a, b)) in gf.iter().zip(&gr).enumerate() {
        assert_eq!(a.dims(), b.dims(), "grad {i} shape");
        assert!(rel_err(a, b) < 1e-5, "grad {i}: {}", rel_err(a, b));
    }
}

#[test]
fn detached_inputs_get_no_gradient_and_bad_shapes_are_errors() {
    let v = vars(DType::F32);
    let x = v[0].as_tensor().detach();
    let y = scaled_residual(&x, v[1].as_tensor(), v[2].as_tensor()).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    assert!(g.get(v[1].as_tensor()).is_some() && g.get(v[2].as_tensor()).is_some());
    let bad = Tensor::zeros(SHAPE.1 + 1, DType::F32, &Device::Cpu).unwrap();
    let e = scaled_residual(v[0].as_tensor(), v[1].as_tensor(), &bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shapes differ"), "{e}");
}
