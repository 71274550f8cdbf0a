//! Tests of the fused optimiser kernels (`kernels::adam_step`,
//! `adam_step_tensors`, `polyak`, `polyak_tensors`) against straightforward
//! f64 reference formulas (PyTorch's Adam without weight decay).

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_nn::kernels::{adam_step, adam_step_tensors, polyak, polyak_tensors, AdamStep};

fn rand_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

fn hyper(t: i32) -> AdamStep {
    let (b1, b2) = (0.9f32, 0.999f32);
    AdamStep {
        lr: 1e-3,
        beta1: b1,
        beta2: b2,
        eps: 1e-8,
        bias_correction1: 1.0 - b1.powi(t),
        bias_correction2: 1.0 - b2.powi(t),
    }
}

/// Reference Adam in f64; returns the parameters after `grads.len()` steps.
fn reference_adam(p0: &[f32], grads: &[Vec<f32>]) -> Vec<f64> {
    let (lr, b1, b2, eps) = (1e-3f64, 0.9f64, 0.999f64, 1e-8f64);
    let mut p: Vec<f64> = p0.iter().map(|&v| v as f64).collect();
    let mut m = vec![0.0f64; p.len()];
    let mut v = vec![0.0f64; p.len()];
    for (t, g) in grads.iter().enumerate() {
        let t = (t + 1) as i32;
        for i in 0..p.len() {
            let gi = g[i] as f64;
            m[i] = b1 * m[i] + (1.0 - b1) * gi;
            v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
            let mh = m[i] / (1.0 - b1.powi(t));
            let vh = v[i] / (1.0 - b2.powi(t));
            p[i] -= lr * mh / (vh.sqrt() + eps);
        }
    }
    p
}

fn assert_close(a: &[f32], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (*x as f64 - y).abs() <= tol * (1.0 + y.abs()),
            "index {i}: {x} vs {y}"
        );
    }
}

#[test]
fn adam_step_matches_reference_small_and_parallel_sizes() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // one buffer below and one above the parallel split threshold
    for n in [37usize, 100_003] {
        let p0 = rand_vec(&mut rng, n);
        let grads: Vec<Vec<f32>> = (0..5).map(|_| rand_vec(&mut rng, n)).collect();
        let (mut p, mut m, mut v) = (p0.clone(), vec![0.0; n], vec![0.0; n]);
        for (t, g) in grads.iter().enumerate() {
            adam_step(&mut p, g, &mut m, &mut v, &hyper(t as i32 + 1)).unwrap();
        }
        let r = reference_adam(&p0, &grads);
        assert_close(&p, &r, 1e-5);
        // the parameters did move (5 steps of ~lr each)
        assert!((p[0] as f64 - p0[0] as f64).abs() > 1e-4);
    }
}

#[test]
fn adam_step_tensors_updates_var_in_place() {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let n = 70_007;
    let p0 = rand_vec(&mut rng, n);
    let grads: Vec<Vec<f32>> = (0..3).map(|_| rand_vec(&mut rng, n)).collect();
    let var = Var::from_vec(p0.clone(), (7, 10_001), &dev).unwrap();
    let m = var.zeros_like().unwrap();
    let v = var.zeros_like().unwrap();
    for (t, g) in grads.iter().enumerate() {
        let gt = Tensor::from_vec(g.clone(), var.shape(), &dev).unwrap();
        assert!(adam_step_tensors(var.as_tensor(), &gt, &m, &v, &hyper(t as i32 + 1)).unwrap());
    }
    let got = var.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_close(&got, &reference_adam(&p0, &grads), 1e-5);
}

#[test]
fn fused_tensor_kernels_decline_other_dtypes_and_sizes() {
    let dev = Device::Cpu;
    let p = Tensor::zeros(8, DType::F64, &dev).unwrap();
    let g = Tensor::ones(8, DType::F64, &dev).unwrap();
    assert!(!adam_step_tensors(
        &p,
        &g,
        &p.zeros_like().unwrap(),
        &p.zeros_like().unwrap(),
        &hyper(1)
    )
    .unwrap());
    assert!(!polyak_tensors(&p, &g, 0.5).unwrap());
    let p32 = Tensor::zeros(8, DType::F32, &dev).unwrap();
    let g7 = Tensor::ones(7, DType::F32, &dev).unwrap();
    assert!(!polyak_tensors(&p32, &g7, 0.5).unwrap());
    assert_eq!(
        p.to_vec1::<f64>().unwrap(),
        vec![0.0; 8],
        "declined call changed the target"
    );
}

#[test]
fn slice_kernels_reject_length_mismatch() {
    let mut p = vec![0.0f32; 4];
    let g = vec![0.0f32; 3];
    let (mut m, mut v) = (vec![0.0f32; 4], vec![0.0f32; 4]);
    assert!(adam_step(&mut p, &g, &mut m, &mut v, &hyper(1)).is_err());
    assert!(polyak(&mut p, &g, 0.1).is_err());
}

#[test]
fn polyak_mixes_target_towards_source() {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for n in [5usize, 65_537] {
        let t0 = rand_vec(&mut rng, n);
        let s = rand_vec(&mut rng, n);
        let tau = 0.05f32;
        let expect: Vec<f64> = t0
            .iter()
            .zip(&s)
            .map(|(&t, &s)| (1.0 - tau as f64) * t as f64 + tau as f64 * s as f64)
            .collect();
        let mut t = t0.clone();
        polyak(&mut t, &s, tau).unwrap();
        assert_close(&t, &expect, 1e-6);
        let tv = Var::from_vec(t0.clone(), n, &dev).unwrap();
        let st = Tensor::from_vec(s.clone(), n, &dev).unwrap();
        assert!(polyak_tensors(tv.as_tensor(), &st, tau).unwrap());
        assert_close(&tv.to_vec1::<f32>().unwrap(), &expect, 1e-6);
    }
}
