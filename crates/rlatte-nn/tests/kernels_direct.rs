//! Correctness guard for the direct kernels (AVX-512 and AVX2; stride 1 and
//! 2, no padding): forward output and every gradient against candle's own
//! conv2d on random shapes (odd channel counts, batch 1 and odd batches, 1×1
//! (sgemm path) to 5×5 kernels, widths unlike heights), against the im2col
//! path on the encoder's full-size shapes, and "on this CPU they really
//! run". Every comparison runs the fast path at each vector level the CPU
//! has (AVX2 through the instruction-set cap on an AVX-512 machine).
//!
//! One test function per concern, all in one binary that sets the
//! process-wide instruction-set cap around each fast run (tests in this
//! binary run one at a time, see `LOCK`); the choice of kernels (direct or
//! im2col) travels with each convolution's `ConvParams::compute`.

use std::sync::Mutex;

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_nn::kernels::{
    accepts_u8_input, conv2d, cpu_isa, cpu_isa_env_cap, detected_cpu_isa, direct_kernels_available,
    kernels_in_use, reference_conv2d, set_cpu_isa_cap, Compute, ConvIsa, ConvParams, CpuIsa,
    Kernels,
};

const RTOL: f32 = 1e-4;

/// Serialises the tests: they set the process-wide cap.
static LOCK: Mutex<()> = Mutex::new(());

/// The vector levels the fast path is checked at: AVX2 and AVX-512 where the
/// CPU has them (the lower one through the cap), else the one it has; never
/// above the cap of `RLATTE_CPU_ISA`, which the tests may run under.
fn levels() -> Vec<CpuIsa> {
    let top = env_level().min(CpuIsa::Avx512);
    let v: Vec<CpuIsa> = [CpuIsa::Avx2, CpuIsa::Avx512]
        .into_iter()
        .filter(|&l| l <= top)
        .collect();
    if v.is_empty() {
        vec![top]
    } else {
        v
    }
}

/// The level the environment's cap leaves.
fn env_level() -> CpuIsa {
    match cpu_isa_env_cap() {
        Ok(Some(cap)) => detected_cpu_isa().min(cap),
        _ => detected_cpu_isa(),
    }
}

/// `f` with the instruction set capped at `isa`.
fn at<R>(isa: CpuIsa, f: impl FnOnce() -> R) -> R {
    set_cpu_isa_cap(Some(isa));
    let r = f();
    set_cpu_isa_cap(None);
    r
}

#[derive(Debug, Clone, Copy)]
struct Case {
    batch: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    relu: bool,
    bias: bool,
    input_grad: bool,
}

type Conv = fn(&Tensor, &Tensor, Option<&Tensor>, ConvParams) -> candle_core::Result<Tensor>;

/// `max |a - b| / max |b|`.
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len(), "shapes differ");
    let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-20);
    a.iter()
        .zip(&b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

/// (y, dx, dw, db) of `sum(conv(x) ⊙ r)` from fixed random data.
fn run(c: &Case, seed: u64, f: Conv) -> Vec<Option<Tensor>> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut randn =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect() };
    let (oh, ow) = ((c.h - c.k) / c.stride + 1, (c.w - c.k) / c.stride + 1);
    let x = Var::from_vec(
        randn(c.batch * c.c_in * c.h * c.w),
        (c.batch, c.c_in, c.h, c.w),
        &dev,
    )
    .unwrap();
    let w = Var::from_vec(
        randn(c.c_out * c.c_in * c.k * c.k),
        (c.c_out, c.c_in, c.k, c.k),
        &dev,
    )
    .unwrap();
    let b = Var::from_vec(randn(c.c_out), c.c_out, &dev).unwrap();
    let r = Tensor::from_vec(
        randn(c.batch * c.c_out * oh * ow),
        (c.batch, c.c_out, oh, ow),
        &dev,
    )
    .unwrap();
    let p = ConvParams {
        stride: c.stride,
        padding: 0,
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
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    vec![
        Some(y),
        g.get(x.as_tensor()).cloned(),
        g.get(w.as_tensor()).cloned(),
        g.get(b.as_tensor()).cloned(),
    ]
}

fn compare(c: &Case, seed: u64, fast: Conv, reference: Conv) {
    let b = run(c, seed, reference);
    for isa in levels() {
        let a = at(isa, || run(c, seed, fast));
        compare_runs(c, isa, &a, &b);
    }
}

fn compare_runs(c: &Case, isa: CpuIsa, a: &[Option<Tensor>], b: &[Option<Tensor>]) {
    for (i, name) in ["y", "dx", "dw", "db"].iter().enumerate() {
        match (&a[i], &b[i]) {
            (Some(x), Some(y)) => {
                assert_eq!(x.dims(), y.dims(), "{isa} {c:?}: {name} shape");
                let e = rel_err(x, y);
                assert!(e <= RTOL, "{isa} {c:?}: {name} rel err {e}");
            }
            (None, None) => {}
            (x, y) => panic!(
                "{c:?}: {name} presence differs: {} vs {}",
                x.is_some(),
                y.is_some()
            ),
        }
    }
    assert_eq!(a[1].is_some(), c.input_grad, "{c:?}: dx presence");
    assert_eq!(a[3].is_some(), c.bias, "{c:?}: db presence");
}

#[test]
fn direct_kernels_run_where_the_cpu_has_avx2_or_avx512() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    #[cfg(target_arch = "x86_64")]
    let has = (
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
        std::arch::is_x86_feature_detected!("avx512f"),
    );
    #[cfg(not(target_arch = "x86_64"))]
    let has = (false, false);
    // the detection agrees with the CPU's own report
    let want = if has.1 {
        CpuIsa::Avx512
    } else if has.0 {
        CpuIsa::Avx2
    } else {
        CpuIsa::Portable
    };
    assert_eq!(detected_cpu_isa().min(CpuIsa::Avx512), want);
    for isa in levels() {
        at(isa, || {
            assert_eq!(cpu_isa().min(CpuIsa::Avx512), isa);
            assert_eq!(direct_kernels_available(), isa >= CpuIsa::Avx2);
            let kind = kernels_in_use(Compute::F32).isa;
            match isa {
                CpuIsa::Portable => assert_eq!(kind, ConvIsa::Im2colGemm),
                CpuIsa::Avx2 => assert_eq!(kind, ConvIsa::Avx2),
                _ => assert_eq!(kind, ConvIsa::Avx512),
            }
            let im2col = Compute::F32.with_kernels(Kernels::Im2col);
            assert_eq!(kernels_in_use(im2col).isa, ConvIsa::Im2colGemm);
            assert_eq!(kernels_in_use(Compute::REFERENCE).isa, ConvIsa::Reference);
        });
    }
}

#[test]
fn random_stride1_unpadded_shapes_match_candle() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for i in 0..50 {
        let k = [1usize, 1, 2, 3, 3, 3, 5][rng.gen_range(0..7)];
        let c = Case {
            batch: [1usize, 1, 2, 3, 5, 9, 17][rng.gen_range(0..7)],
            c_in: [1usize, 3, 5, 10, 17, 30, 32][rng.gen_range(0..7)],
            h: rng.gen_range(k..=23),
            w: rng.gen_range(k..=40),
            c_out: [1usize, 2, 7, 8, 9, 16, 30, 33][rng.gen_range(0..8)],
            k,
            stride: 1,
            relu: rng.gen_bool(0.5),
            bias: rng.gen_bool(0.7),
            input_grad: rng.gen_bool(0.7),
        };
        compare(&c, 100 + i, conv2d, reference_conv2d);
    }
}

/// Stride 2 (the first layers): the forward on the parity phases, and the
/// weight and bias gradients when no input gradient is needed (with one, the
/// backward is the im2col path's). candle's reference gets dx's width wrong
/// unless H and W leave the same remainder mod 2, hence W = H + 2j.
#[test]
fn random_stride2_unpadded_shapes_match_candle() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for i in 0..40 {
        let k = [2usize, 3, 3, 5][rng.gen_range(0..4)];
        let h = rng.gen_range(k..=30);
        let c = Case {
            batch: [1usize, 1, 2, 3, 7][rng.gen_range(0..5)],
            c_in: [1usize, 3, 9, 10][rng.gen_range(0..4)],
            h,
            w: h + 2 * rng.gen_range(0..=3usize),
            c_out: [1usize, 5, 10, 16, 32][rng.gen_range(0..5)],
            k,
            stride: 2,
            relu: rng.gen_bool(0.6),
            bias: rng.gen_bool(0.7),
            input_grad: rng.gen_bool(0.3),
        };
        compare(&c, 500 + i, conv2d, reference_conv2d);
    }
    // the encoders' first layers at full size (small batch)
    for (i, &(batch, c_in, c_out)) in [(2usize, 9usize, 32usize), (6, 3, 10), (1, 9, 32)]
        .iter()
        .enumerate()
    {
        let c = Case {
            batch,
            c_in,
            h: 84,
            w: 84,
            c_out,
            k: 3,
            stride: 2,
            relu: true,
            bias: true,
            input_grad: false,
        };
        compare(&c, 900 + i as u64, conv2d, reference_conv2d);
    }
}

#[test]
fn direct_matches_im2col_path_on_encoder_shapes() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    fn im2col_path(
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        p: ConvParams,
    ) -> candle_core::Result<Tensor> {
        let p = ConvParams {
            compute: p.compute.with_kernels(Kernels::Im2col),
            ..p
        };
        conv2d(x, w, b, p)
    }
    // forward of direct against im2col, then forward and backward of each
    // against candle
    let shapes = [
        (3, 30, 41, 32, 3), // R-LAtte f1 / g1
        (2, 32, 39, 32, 3), // 32→32 3×3
        (1, 32, 35, 32, 1), // q, v, h 1×1 (the sgemm path: direct declines K = 1)
        (1, 32, 35, 32, 3), // batch 1: positions split across threads
        (1, 32, 37, 32, 3), // acting
        (2, 32, 41, 64, 3), // the wide RAD encoder of the BC study
    ];
    for (i, &(batch, c_in, hw, c_out, k)) in shapes.iter().enumerate() {
        let c = Case {
            batch,
            c_in,
            h: hw,
            w: hw,
            c_out,
            k,
            stride: 1,
            relu: k == 3,
            bias: true,
            input_grad: true,
        };
        // forward of the two fast paths
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
        let xv: Vec<f32> = (0..batch * c_in * hw * hw)
            .map(|_| rng.gen_range(-1.0f32..1.0))
            .collect();
        let wv: Vec<f32> = (0..c_out * c_in * k * k)
            .map(|_| rng.gen_range(-0.2f32..0.2))
            .collect();
        let x = Tensor::from_vec(xv, (batch, c_in, hw, hw), &dev).unwrap();
        let w = Tensor::from_vec(wv, (c_out, c_in, k, k), &dev).unwrap();
        let b = Tensor::ones(c_out, candle_core::DType::F32, &dev).unwrap();
        let p = ConvParams {
            stride: 1,
            padding: 0,
            relu: c.relu,
            input_grad: true,
            compute: Compute::F32,
        };
        let direct = conv2d(&x, &w, Some(&b), p).unwrap();
        let other = im2col_path(&x, &w, Some(&b), p).unwrap();
        let e = rel_err(&direct, &other);
        assert!(e <= RTOL, "{c:?}: direct vs im2col forward rel err {e}");
        compare(&c, 1000 + i as u64, conv2d, reference_conv2d);
        compare(&c, 1100 + i as u64, im2col_path, reference_conv2d);
    }
}

/// (y, dw, db) of `sum(conv(x) ⊙ r)` for raw pixels `px` given as `u8` or
/// as the same values in f32.
fn run_pixels(c: &Case, px: &[u8], as_u8: bool, seed: u64) -> Vec<Tensor> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut randn =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-0.01f32..0.01)).collect() };
    let (oh, ow) = ((c.h - c.k) / c.stride + 1, (c.w - c.k) / c.stride + 1);
    let shape = (c.batch, c.c_in, c.h, c.w);
    let x = Tensor::from_slice(px, shape, &dev).unwrap();
    let x = if as_u8 {
        x
    } else {
        x.to_dtype(candle_core::DType::F32).unwrap()
    };
    let w = Var::from_vec(
        randn(c.c_out * c.c_in * c.k * c.k),
        (c.c_out, c.c_in, c.k, c.k),
        &dev,
    )
    .unwrap();
    let b = Var::from_vec(randn(c.c_out), c.c_out, &dev).unwrap();
    let r = Tensor::from_vec(
        randn(c.batch * c.c_out * oh * ow),
        (c.batch, c.c_out, oh, ow),
        &dev,
    )
    .unwrap();
    let p = ConvParams {
        stride: c.stride,
        padding: 0,
        relu: c.relu,
        input_grad: false,
        compute: Compute::F32,
    };
    if as_u8 && c.stride == 2 && direct_kernels_available() {
        assert!(
            accepts_u8_input(&x, w.as_tensor(), Some(b.as_tensor()), p),
            "{c:?}: u8 input should run on the direct kernels"
        );
    }
    let y = conv2d(&x, w.as_tensor(), Some(b.as_tensor()), p).unwrap();
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    vec![
        y,
        g.get(w.as_tensor()).cloned().expect("dw"),
        g.get(b.as_tensor()).cloned().expect("db"),
    ]
}

#[test]
fn u8_pixels_give_the_same_output_and_gradients_as_f32() {
    let _guard = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // stride 2 (read as u8 by the direct kernels; odd and even sizes, batch
    // 1 takes the acting path) and stride 1 (converted to f32 first)
    for (batch, c_in, h, w, stride) in [
        (1, 9, 20, 20, 2),
        (3, 3, 17, 21, 2),
        (6, 9, 24, 24, 2),
        (2, 9, 35, 84, 2),
        (2, 4, 9, 11, 1),
    ] {
        let c = Case {
            batch,
            c_in,
            h,
            w,
            c_out: 5,
            k: 3,
            stride,
            relu: true,
            bias: true,
            input_grad: false,
        };
        let px: Vec<u8> = (0..batch * c_in * h * w).map(|_| rng.gen()).collect();
        for isa in levels() {
            let (a, b) = at(isa, || {
                (run_pixels(&c, &px, true, 5), run_pixels(&c, &px, false, 5))
            });
            for (name, (x, y)) in ["y", "dw", "db"].iter().zip(a.iter().zip(&b)) {
                assert_eq!(x.dims(), y.dims(), "{isa} {c:?}: {name} shape");
                let e = rel_err(x, y);
                assert!(e <= 1e-6, "{isa} {c:?}: {name} rel err {e}");
            }
        }
    }
}
