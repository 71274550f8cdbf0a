//! Correctness guard for the fast CPU convolution (`kernels::conv2d`): forward
//! output and every gradient (dx, dw, db) against candle's own conv2d
//! (`kernels::reference_conv2d`) on random shapes, strides, paddings and batch
//! sizes, plus central finite differences on tiny cases.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_nn::kernels::{conv2d, reference_conv2d, uses_fast_path, Compute, ConvParams};

mod common;

const RTOL: f32 = 1e-4;

/// One convolution problem.
#[derive(Debug, Clone, Copy)]
struct Case {
    batch: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
    relu: bool,
    bias: bool,
    input_grad: bool,
}

fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

/// `max |a - b| / max |b|` over the two tensors (max-norm relative error).
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len(), "shapes differ");
    let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-20);
    let diff = a
        .iter()
        .zip(&b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    diff / scale
}

/// Runs `f` (fast or reference) on fresh variables built from the same data and
/// returns (output, dx, dw, db) for the loss `sum(y ⊙ r)`.
fn run(
    case: &Case,
    data: &(Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>),
    f: fn(&Tensor, &Tensor, Option<&Tensor>, ConvParams) -> candle_core::Result<Tensor>,
) -> (Tensor, Option<Tensor>, Tensor, Option<Tensor>) {
    let dev = Device::Cpu;
    let c = case;
    let x = Var::from_vec(data.0.clone(), (c.batch, c.c_in, c.h, c.w), &dev).unwrap();
    let w = Var::from_vec(data.1.clone(), (c.c_out, c.c_in, c.k, c.k), &dev).unwrap();
    let b = Var::from_vec(data.2.clone(), c.c_out, &dev).unwrap();
    let p = ConvParams {
        stride: c.stride,
        padding: c.padding,
        relu: c.relu,
        input_grad: c.input_grad,
        compute: Compute::F32,
    };
    let y = f(
        x.as_tensor(),
        w.as_tensor(),
        c.bias.then_some(b.as_tensor()),
        p,
    )
    .unwrap();
    let r = Tensor::from_vec(data.3.clone(), y.shape(), &dev).unwrap();
    let loss = (&y * &r).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let dx = grads.get(x.as_tensor()).cloned();
    let dw = grads
        .get(w.as_tensor())
        .cloned()
        .expect("weight gradient missing");
    let db = grads.get(b.as_tensor()).cloned();
    (y, dx, dw, db)
}

fn check(case: &Case, rng: &mut ChaCha8Rng) {
    let c = case;
    let oh = (c.h + 2 * c.padding - c.k) / c.stride + 1;
    let ow = (c.w + 2 * c.padding - c.k) / c.stride + 1;
    let data = (
        randn(rng, c.batch * c.c_in * c.h * c.w),
        randn(rng, c.c_out * c.c_in * c.k * c.k),
        randn(rng, c.c_out),
        randn(rng, c.batch * c.c_out * oh * ow),
    );
    let x = Tensor::from_vec(data.0.clone(), (c.batch, c.c_in, c.h, c.w), &Device::Cpu).unwrap();
    let w = Tensor::from_vec(data.1.clone(), (c.c_out, c.c_in, c.k, c.k), &Device::Cpu).unwrap();
    let p = ConvParams {
        stride: c.stride,
        padding: c.padding,
        relu: c.relu,
        input_grad: c.input_grad,
        compute: Compute::F32,
    };
    assert!(
        uses_fast_path(&x, &w, None, p),
        "{c:?} should take the fast path"
    );

    let (yf, dxf, dwf, dbf) = run(c, &data, conv2d);
    let (yr, dxr, dwr, dbr) = run(c, &data, reference_conv2d);
    assert_eq!(yf.dims(), yr.dims(), "{c:?}: output shape");
    let e = rel_err(&yf, &yr);
    assert!(e <= RTOL, "{c:?}: forward rel err {e}");
    let e = rel_err(&dwf, &dwr);
    assert!(e <= RTOL, "{c:?}: dw rel err {e}");
    match (dxf, dxr) {
        (Some(a), Some(b)) => {
            assert!(
                c.input_grad,
                "{c:?}: input gradient although input_grad is false"
            );
            let e = rel_err(&a, &b);
            assert!(e <= RTOL, "{c:?}: dx rel err {e}");
        }
        (None, None) => assert!(!c.input_grad, "{c:?}: input gradient missing"),
        (a, b) => panic!(
            "{c:?}: input gradient presence differs: fast {} reference {}",
            a.is_some(),
            b.is_some()
        ),
    }
    match (dbf, dbr) {
        (Some(a), Some(b)) => {
            assert!(c.bias);
            let e = rel_err(&a, &b);
            assert!(e <= RTOL, "{c:?}: db rel err {e}");
        }
        (None, None) => assert!(!c.bias, "{c:?}: bias gradient missing"),
        (a, b) => panic!(
            "{c:?}: bias gradient presence differs: fast {} reference {}",
            a.is_some(),
            b.is_some()
        ),
    }
}

#[test]
fn encoder_like_shapes_match_candle() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let base = Case {
        batch: 3,
        c_in: 9,
        h: 20,
        w: 20,
        c_out: 8,
        k: 3,
        stride: 2,
        padding: 0,
        relu: true,
        bias: true,
        input_grad: false,
    };
    let cases = [
        base,                      // first pixel layer (3k → F, stride 2)
        Case { batch: 1, ..base }, // batch 1
        Case {
            c_in: 8,
            h: 11,
            w: 11,
            stride: 1,
            input_grad: true,
            ..base
        }, // 32→32 stride 1
        Case {
            batch: 9,
            c_in: 3,
            c_out: 5,
            ..base
        }, // per-frame p as batch 3B
        Case {
            c_in: 8,
            h: 7,
            w: 7,
            k: 1,
            stride: 1,
            relu: false,
            input_grad: true,
            ..base
        }, // 1×1 q, v, h
        Case {
            batch: 1,
            c_in: 8,
            h: 7,
            w: 7,
            k: 1,
            stride: 1,
            relu: false,
            input_grad: true,
            ..base
        },
    ];
    for c in &cases {
        check(c, &mut rng);
    }
}

/// Dreamer's deep encoder layers (few output positions over long patches:
/// the im2col path, several samples per GEMM, see `direct::prefers_gemm`),
/// and padded small layers, at batch sizes that leave a short last group.
#[test]
fn few_position_layers_share_gemms_and_match_candle() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let base = Case {
        batch: 13,
        c_in: 64,
        h: 6,
        w: 6,
        c_out: 9,
        k: 4,
        stride: 2,
        padding: 0,
        relu: true,
        bias: true,
        input_grad: true,
    };
    let cases = [
        base, // 2×2 outputs over 1,024-long patches
        Case { batch: 1, ..base },
        Case {
            batch: 29,
            c_in: 65,
            h: 14,
            w: 14,
            c_out: 5,
            relu: false,
            ..base
        }, // 6×6 outputs
        Case {
            batch: 37,
            c_in: 3,
            h: 7,
            w: 7,
            c_out: 4,
            k: 3,
            padding: 1,
            input_grad: false,
            ..base
        }, // padded, 4×4 outputs
    ];
    for c in &cases {
        check(c, &mut rng);
    }
}

#[test]
fn random_shapes_strides_paddings_match_candle() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    for _ in 0..60 {
        let k = [1usize, 2, 3, 3, 5][rng.gen_range(0..5)];
        let padding = rng.gen_range(0..=2usize);
        let stride = rng.gen_range(1..=3usize);
        let h = rng.gen_range(k..=11);
        // candle's own conv2d backward derives the output padding of its
        // transposed conv from the height alone, so the reference needs both
        // axes to leave the same remainder modulo the stride; the width still
        // differs from the height.
        let w = h + stride * rng.gen_range(0..=2usize);
        let c = Case {
            batch: [1usize, 2, 3, 5, 7][rng.gen_range(0..5)],
            c_in: rng.gen_range(1..=6),
            h,
            w,
            c_out: rng.gen_range(1..=7),
            k,
            stride,
            padding,
            relu: rng.gen_bool(0.5),
            bias: rng.gen_bool(0.7),
            input_grad: rng.gen_bool(0.6),
        };
        check(&c, &mut rng);
    }
}

#[test]
fn input_grad_off_gives_no_input_gradient_and_weight_grad_unchanged() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let c = Case {
        batch: 2,
        c_in: 3,
        h: 9,
        w: 9,
        c_out: 4,
        k: 3,
        stride: 2,
        padding: 0,
        relu: true,
        bias: true,
        input_grad: false,
    };
    check(&c, &mut rng);
    let on = Case {
        input_grad: true,
        ..c
    };
    let data = (
        randn(&mut rng, 2 * 3 * 81),
        randn(&mut rng, 4 * 27),
        randn(&mut rng, 4),
        randn(&mut rng, 2 * 4 * 16),
    );
    let (_, dx_off, dw_off, _) = run(&c, &data, conv2d);
    let (_, dx_on, dw_on, _) = run(&on, &data, conv2d);
    assert!(
        dx_off.is_none(),
        "input gradient computed although input_grad is false"
    );
    assert!(dx_on.is_some(), "input gradient missing with input_grad on");
    assert!(
        rel_err(&dw_off, &dw_on) == 0.0,
        "weight gradient depends on input_grad"
    );
}

#[test]
fn constant_weights_still_give_input_gradient() {
    // A weight that is not a variable: only dx (and db) are needed.
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let xv = randn(&mut rng, 2 * 4 * 6 * 6);
    let wv = randn(&mut rng, 3 * 4 * 9);
    let p = ConvParams {
        stride: 1,
        padding: 1,
        relu: true,
        input_grad: true,
        compute: Compute::F32,
    };
    let mut dxs = vec![];
    for f in [
        conv2d as fn(&Tensor, &Tensor, Option<&Tensor>, ConvParams) -> candle_core::Result<Tensor>,
        reference_conv2d,
    ] {
        let x = Var::from_vec(xv.clone(), (2, 4, 6, 6), &dev).unwrap();
        let w = Tensor::from_vec(wv.clone(), (3, 4, 3, 3), &dev).unwrap();
        let y = f(x.as_tensor(), &w, None, p).unwrap();
        let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        dxs.push(g.get(x.as_tensor()).cloned().expect("dx missing"));
    }
    let e = rel_err(&dxs[0], &dxs[1]);
    assert!(e <= RTOL, "dx rel err {e}");
}

#[test]
fn non_f32_falls_back_to_candle() {
    let dev = Device::Cpu;
    let x = common::randn(241, 0f64, 1.0, (2, 3, 7, 7), &dev);
    let w = common::randn(242, 0f64, 1.0, (4, 3, 3, 3), &dev);
    let b = common::randn(243, 0f64, 1.0, 4, &dev);
    let p = ConvParams {
        stride: 2,
        padding: 1,
        relu: true,
        input_grad: true,
        compute: Compute::F32,
    };
    assert!(!uses_fast_path(&x, &w, Some(&b), p));
    let y = conv2d(&x, &w, Some(&b), p).unwrap();
    let r = reference_conv2d(&x, &w, Some(&b), p).unwrap();
    assert_eq!(y.dtype(), DType::F64);
    let d = (y - r)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert_eq!(d, 0.0);
    // f32 on the CPU does take the fast path
    let xf = x.to_dtype(DType::F32).unwrap();
    let wf = w.to_dtype(DType::F32).unwrap();
    assert!(uses_fast_path(&xf, &wf, None, p));
}

#[test]
fn non_contiguous_input_gives_the_same_result() {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x = Tensor::from_vec(randn(&mut rng, 2 * 3 * 8 * 8), (2, 3, 8, 8), &dev).unwrap();
    let xt = x.transpose(2, 3).unwrap(); // non-contiguous view
    let w = Tensor::from_vec(randn(&mut rng, 5 * 27), (5, 3, 3, 3), &dev).unwrap();
    let p = ConvParams {
        stride: 1,
        padding: 0,
        relu: true,
        input_grad: true,
        compute: Compute::F32,
    };
    let a = conv2d(&xt, &w, None, p).unwrap();
    let b = reference_conv2d(&xt, &w, None, p).unwrap();
    assert!(rel_err(&a, &b) <= RTOL);
}

/// Central finite differences through the fast op, on every element of x, w
/// and b. Without ReLU the loss is `L = ½ Σ (y ⊙ r)²` (quadratic, so central
/// differences are exact up to rounding); with ReLU it is `L = Σ y ⊙ r` with a
/// small ε, and coordinates whose ±ε perturbation flips a ReLU are skipped
/// (few; the test fails if they are not).
#[test]
fn finite_differences_match_fast_gradients() {
    let dev = Device::Cpu;
    for (seed, relu, stride, padding) in [
        (1u64, false, 1usize, 1usize),
        (2, true, 2, 0),
        (3, true, 1, 1),
        // stride 1, no padding: the direct AVX-512 kernels where available
        (4, true, 1, 0),
        (5, false, 1, 0),
    ] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (bn, ci, hw, co, k) = (2usize, 2usize, 5usize, 3usize, 3usize);
        let xv = randn(&mut rng, bn * ci * hw * hw);
        let wv = randn(&mut rng, co * ci * k * k);
        let bv = randn(&mut rng, co);
        let p = ConvParams {
            stride,
            padding,
            relu,
            input_grad: true,
            compute: Compute::F32,
        };
        let oh = (hw + 2 * padding - k) / stride + 1;
        let rv = randn(&mut rng, bn * co * oh * oh);
        let r = Tensor::from_vec(rv, (bn, co, oh, oh), &dev).unwrap();
        let eval = |xv: &[f32], wv: &[f32], bv: &[f32]| -> (f64, Vec<f32>) {
            let x = Tensor::from_vec(xv.to_vec(), (bn, ci, hw, hw), &dev).unwrap();
            let w = Tensor::from_vec(wv.to_vec(), (co, ci, k, k), &dev).unwrap();
            let b = Tensor::from_vec(bv.to_vec(), co, &dev).unwrap();
            let y = conv2d(&x, &w, Some(&b), p).unwrap();
            let yv = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let rv = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let l: f64 = yv
                .iter()
                .zip(&rv)
                .map(|(a, b)| {
                    let t = *a as f64 * *b as f64;
                    if relu {
                        t
                    } else {
                        0.5 * t * t
                    }
                })
                .sum();
            (l, yv)
        };
        let x = Var::from_vec(xv.clone(), (bn, ci, hw, hw), &dev).unwrap();
        let w = Var::from_vec(wv.clone(), (co, ci, k, k), &dev).unwrap();
        let b = Var::from_vec(bv.clone(), co, &dev).unwrap();
        let y = conv2d(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()), p).unwrap();
        let yr = (&y * &r).unwrap();
        let loss = if relu {
            yr.sum_all().unwrap()
        } else {
            (yr.sqr().unwrap().sum_all().unwrap() * 0.5).unwrap()
        };
        let g = loss.backward().unwrap();
        let grads: Vec<Vec<f32>> = [x.as_tensor(), w.as_tensor(), b.as_tensor()]
            .iter()
            .map(|t| {
                g.get(t)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect();
        let eps = if relu { 2e-3f32 } else { 2e-2 };
        let (mut checked, mut skipped) = (0, 0);
        for which in 0..3 {
            let n = [xv.len(), wv.len(), bv.len()][which];
            for i in 0..n {
                let mut args = [xv.clone(), wv.clone(), bv.clone()];
                args[which][i] += eps;
                let (lp, yp) = eval(&args[0], &args[1], &args[2]);
                args[which][i] -= 2.0 * eps;
                let (lm, ym) = eval(&args[0], &args[1], &args[2]);
                if relu && yp.iter().zip(&ym).any(|(a, b)| (*a > 0.0) != (*b > 0.0)) {
                    skipped += 1;
                    continue;
                }
                let fd = (lp - lm) / (2.0 * eps as f64);
                let an = grads[which][i] as f64;
                let tol = 3e-3 * (1.0 + an.abs());
                assert!(
                    (fd - an).abs() <= tol,
                    "seed {seed} arg {which} index {i}: fd {fd} vs analytic {an}"
                );
                checked += 1;
            }
        }
        assert!(
            checked > 10 * skipped.max(1),
            "too many skipped coordinates: {checked} checked, {skipped} skipped"
        );
    }
}
