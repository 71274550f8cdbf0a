//! The instruction-set cap (`RLATTE_CPU_ISA`, `set_cpu_isa_cap`) and the
//! kernels of every vector level it selects: the cap lowers the level and
//! never raises it, an invalid environment value is reported and ignored,
//! and at AVX2 (run through the cap on an AVX-512 machine, so CI on either
//! kind covers both paths) and at the CPU's own level the direct
//! convolutions match central finite differences (forward: the same loss
//! evaluated twice; every gradient), the fused attention block matches the
//! composed ops, and the dense layer matches candle's matmul.
//!
//! The tests of this binary set the process-wide cap, so they run one at a
//! time (`LOCK`). Where the CPU lacks a level, the tests assert the fallback
//! (the level the CPU has) instead.

use std::sync::Mutex;

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_nn::kernels::{
    conv2d, cpu_isa, cpu_isa_env_cap, detected_cpu_isa, direct_kernels_available, kernels_in_use,
    linear, reference_conv2d, set_cpu_isa_cap, uses_fast_path, Compute, ConvIsa, ConvParams,
    CpuIsa, Kernels, CPU_ISA_ENV,
};
use rlatte_nn::{attention_block, reference_attention_block, AttentionParams};

mod common;
use common::rel_err;

/// Serialises the tests: they set the process-wide cap.
static LOCK: Mutex<()> = Mutex::new(());

const RTOL: f32 = 1e-4;

/// The vector levels every check runs at: AVX2 and AVX-512 where the CPU
/// has them (the lower one through the cap), else the one level it has;
/// never above the cap of `RLATTE_CPU_ISA`, which the tests may run under.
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

/// The level the environment's cap leaves (the tests may run under
/// `RLATTE_CPU_ISA`).
fn env_level() -> CpuIsa {
    match cpu_isa_env_cap() {
        Ok(Some(cap)) => detected_cpu_isa().min(cap),
        _ => detected_cpu_isa(),
    }
}

/// Runs `f` with the cap at `isa` (and checks that it took), then lifts it.
fn at<R>(isa: CpuIsa, f: impl FnOnce() -> R) -> R {
    set_cpu_isa_cap(Some(isa));
    assert_eq!(
        cpu_isa().min(CpuIsa::Avx512),
        isa.min(env_level()).min(CpuIsa::Avx512)
    );
    let r = f();
    set_cpu_isa_cap(None);
    r
}

#[test]
fn cap_lowers_the_level_and_never_raises_it() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    for cap in CpuIsa::ALL {
        set_cpu_isa_cap(Some(cap));
        let want = cap.min(env_level());
        let got = cpu_isa();
        if want == CpuIsa::Amx {
            // AMX also needs the OS's permission; without it, AVX-512
            assert!(matches!(got, CpuIsa::Amx | CpuIsa::Avx512), "{cap}: {got}");
        } else {
            assert_eq!(got, want, "cap {cap}");
        }
        assert!(got <= detected_cpu_isa());
        assert_eq!(direct_kernels_available(), got >= CpuIsa::Avx2, "cap {cap}");
        let isa = kernels_in_use(Compute::F32).isa;
        let want_isa = match got {
            CpuIsa::Portable => ConvIsa::Im2colGemm,
            CpuIsa::Avx2 => ConvIsa::Avx2,
            CpuIsa::Avx512 | CpuIsa::Amx => ConvIsa::Avx512,
        };
        assert_eq!(isa, want_isa, "cap {cap}");
    }
    set_cpu_isa_cap(None);
    assert_eq!(
        cpu_isa().min(CpuIsa::Avx512),
        env_level().min(CpuIsa::Avx512)
    );
}

/// Child half of [`env_cap_is_read_and_bad_values_are_reported`]: runs only
/// when started by it (with `RLATTE_ISA_CHILD_EXPECT` set).
#[test]
fn env_cap_child() {
    let Ok(expect) = std::env::var("RLATTE_ISA_CHILD_EXPECT") else {
        return;
    };
    let cap = cpu_isa_env_cap();
    match expect.as_str() {
        "none" => assert!(matches!(cap, Ok(None)), "{cap:?}"),
        "error" => {
            let e = cap.expect_err("a bad value is an error").to_string();
            assert!(e.contains(CPU_ISA_ENV) && e.contains("avx-2"), "{e}");
            // ignored: the detected level (but for AMX's permission)
            assert_eq!(
                cpu_isa().min(CpuIsa::Avx512),
                detected_cpu_isa().min(CpuIsa::Avx512)
            );
        }
        level => {
            let level: CpuIsa = level.parse().unwrap();
            assert_eq!(cap.unwrap(), Some(level));
            assert_eq!(
                cpu_isa().min(CpuIsa::Avx512),
                level.min(detected_cpu_isa()).min(CpuIsa::Avx512)
            );
            assert_eq!(direct_kernels_available(), cpu_isa() >= CpuIsa::Avx2);
        }
    }
}

#[test]
fn env_cap_is_read_and_bad_values_are_reported() {
    let exe = std::env::current_exe().unwrap();
    for (value, expect) in [
        ("avx2", "avx2"),
        (" AVX512 ", "avx512"),
        ("portable", "portable"),
        ("", "none"),
        ("avx-2", "error"),
    ] {
        let out = std::process::Command::new(&exe)
            .args(["--exact", "env_cap_child", "--test-threads=1"])
            .env(CPU_ISA_ENV, value)
            .env("RLATTE_ISA_CHILD_EXPECT", expect)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && text.contains("1 passed"),
            "RLATTE_CPU_ISA={value:?}: {text}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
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
    /// ReLU with biases of ±`margin` per channel, far beyond any
    /// pre-activation: every output of a channel is active or none is, so
    /// the loss stays linear in each operand and finite differences exact.
    relu: bool,
}

/// Entries of the three operands and the loss weights of one case.
struct Data {
    x: Vec<f32>,
    w: Vec<f32>,
    b: Vec<f32>,
    r: Vec<f32>,
}

fn data(c: &Case, seed: u64) -> Data {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut u = |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-s..s)).collect() };
    let (oh, ow) = ((c.h - c.k) / c.stride + 1, (c.w - c.k) / c.stride + 1);
    let x = u(c.batch * c.c_in * c.h * c.w, 1.0);
    let w = u(c.c_out * c.c_in * c.k * c.k, 0.3);
    let mut b = u(c.c_out, 0.5);
    if c.relu {
        // |pre-activation| ≤ Σ|w||x| < 0.3·c_in·k² (+ the 1.0 steps below)
        let margin = 0.3 * (c.c_in * c.k * c.k) as f32 + 10.0;
        for (i, v) in b.iter_mut().enumerate() {
            *v = if i % 2 == 0 { margin } else { -margin };
        }
    }
    let r = u(c.batch * c.c_out * oh * ow, 1.0);
    Data { x, w, b, r }
}

/// `Σ conv(x, w, b) ⊙ r` (in f64) and the fast path's gradients.
fn loss_and_grads(c: &Case, d: &Data, grads: bool) -> (f64, Option<[Vec<f32>; 3]>) {
    let dev = Device::Cpu;
    let (oh, ow) = ((c.h - c.k) / c.stride + 1, (c.w - c.k) / c.stride + 1);
    let x = Var::from_vec(d.x.clone(), (c.batch, c.c_in, c.h, c.w), &dev).unwrap();
    let w = Var::from_vec(d.w.clone(), (c.c_out, c.c_in, c.k, c.k), &dev).unwrap();
    let b = Var::from_vec(d.b.clone(), c.c_out, &dev).unwrap();
    let p = ConvParams {
        stride: c.stride,
        padding: 0,
        relu: c.relu,
        input_grad: true,
        compute: Compute::F32,
    };
    assert!(uses_fast_path(
        x.as_tensor(),
        w.as_tensor(),
        Some(b.as_tensor()),
        p
    ));
    let y = conv2d(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()), p).unwrap();
    let yv = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let loss: f64 = yv
        .iter()
        .zip(&d.r)
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum();
    if !grads {
        return (loss, None);
    }
    let r = Tensor::from_vec(d.r.clone(), (c.batch, c.c_out, oh, ow), &dev).unwrap();
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let get = |v: &Var| {
        g.get(v.as_tensor())
            .expect("gradient")
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    (loss, Some([get(&x), get(&w), get(&b)]))
}

/// Central differences of the loss at up to 12 spread entries of each
/// operand (step 1: the loss is linear in each, so the step adds no
/// truncation error) against the fast gradients; max-norm relative error
/// per operand, and the forward's loss against candle's.
fn check_case(c: &Case, seed: u64) {
    let d = data(c, seed);
    let grads = loss_and_grads(c, &d, true).1.unwrap();
    // the forward against candle's conv2d
    {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(d.x.clone(), (c.batch, c.c_in, c.h, c.w), &dev).unwrap();
        let w = Tensor::from_vec(d.w.clone(), (c.c_out, c.c_in, c.k, c.k), &dev).unwrap();
        let b = Tensor::from_vec(d.b.clone(), c.c_out, &dev).unwrap();
        let p = ConvParams {
            stride: c.stride,
            padding: 0,
            relu: c.relu,
            input_grad: true,
            compute: Compute::F32,
        };
        let fast = conv2d(&x, &w, Some(&b), p).unwrap();
        let slow = reference_conv2d(&x, &w, Some(&b), p).unwrap();
        let e = rel_err(&fast, &slow);
        assert!(e <= RTOL, "{c:?}: forward rel err {e}");
    }
    let h = 1.0f32;
    for (which, name) in ["x", "w", "b"].iter().enumerate() {
        let n = grads[which].len();
        let picks: Vec<usize> = (0..n.min(12)).map(|i| i * n / n.min(12)).collect();
        let mut worst = 0.0f64;
        let scale = grads[which]
            .iter()
            .fold(0.0f64, |m, &v| m.max((v as f64).abs()))
            .max(1e-20);
        for &i in &picks {
            let shifted = |s: f32| {
                let mut e = Data {
                    x: d.x.clone(),
                    w: d.w.clone(),
                    b: d.b.clone(),
                    r: d.r.clone(),
                };
                [&mut e.x, &mut e.w, &mut e.b][which][i] += s;
                loss_and_grads(c, &e, false).0
            };
            let fd = (shifted(h) - shifted(-h)) / (2.0 * h as f64);
            worst = worst.max((fd - grads[which][i] as f64).abs());
        }
        let e = worst / scale;
        assert!(
            e <= RTOL as f64,
            "{c:?}: d{name} vs finite differences: rel err {e}"
        );
        assert!(
            scale > 1e-3,
            "{c:?}: d{name} vanishes, the check is vacuous"
        );
    }
}

#[test]
fn direct_kernels_match_finite_differences_at_every_level() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    for isa in levels() {
        at(isa, || {
            let expect = match isa {
                CpuIsa::Portable => ConvIsa::Im2colGemm,
                CpuIsa::Avx2 => ConvIsa::Avx2,
                _ => ConvIsa::Avx512,
            };
            assert_eq!(kernels_in_use(Compute::F32).isa, expect);
            let mut rng = ChaCha8Rng::seed_from_u64(18);
            for i in 0..14 {
                let stride = if i % 3 == 2 { 2 } else { 1 };
                let k = [2usize, 3, 3, 5][rng.gen_range(0..4)];
                let h = rng.gen_range(k + 1..=21);
                let c = Case {
                    batch: [1usize, 1, 2, 3][rng.gen_range(0..4)],
                    c_in: [1usize, 3, 5, 9][rng.gen_range(0..4)],
                    h,
                    // stride 2: W = H + 2j (candle's dx width, see kernels_direct)
                    w: h + if stride == 2 {
                        2 * rng.gen_range(0..=2usize)
                    } else {
                        rng.gen_range(0..=19usize)
                    },
                    c_out: [1usize, 3, 4, 5, 7, 9][rng.gen_range(0..6)],
                    k,
                    stride,
                    relu: rng.gen_bool(0.5),
                };
                check_case(&c, 1800 + i);
            }
        });
    }
}

/// Row geometry the forward stores compactly (rows of ≥ 16 positions) and
/// through the wide scratch, at the full width of an encoder layer.
#[test]
fn direct_kernels_match_finite_differences_on_encoder_widths() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    for isa in levels() {
        at(isa, || {
            for (i, &(batch, c_in, hw, c_out, stride)) in [
                (1usize, 32usize, 41usize, 32usize, 1usize),
                (2, 9, 42, 32, 2),
            ]
            .iter()
            .enumerate()
            {
                let c = Case {
                    batch,
                    c_in,
                    h: hw,
                    w: hw,
                    c_out,
                    k: 3,
                    stride,
                    relu: false,
                };
                check_case(&c, 1900 + i as u64);
            }
        });
    }
}

#[test]
fn attention_block_and_linear_match_candle_at_every_level() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(181);
    let mut t = |shape: &[usize], s: f32| -> Var {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-s..s)).collect();
        Var::from_vec(v, shape, &dev).unwrap()
    };
    let (b, c, h, w) = (3, 10, 9, 11);
    let xf = t(&[b, c, h, w], 1.5);
    let xg = t(&[b, c, h, w], 1.5);
    let ps: Vec<Var> = vec![
        t(&[c, c, 1, 1], 0.8),
        t(&[c], 0.3),
        t(&[c, c, 1, 1], 0.8),
        t(&[c], 0.3),
        t(&[c, c, 1, 1], 0.8),
        t(&[c], 0.3),
        t(&[c], 1.0),
    ];
    let lx = t(&[5, 301], 1.0);
    let lw = t(&[7, 301], 0.2);
    let lb = t(&[7], 0.2);
    let lx1 = t(&[1, 301], 1.0);
    let params = || AttentionParams {
        q: (ps[0].as_tensor(), ps[1].as_tensor()),
        v: (ps[2].as_tensor(), ps[3].as_tensor()),
        h: (ps[4].as_tensor(), ps[5].as_tensor()),
        sigma: ps[6].as_tensor(),
        compute: Compute::F32,
    };
    let all: Vec<&Var> = [&xf, &xg].into_iter().chain(ps.iter()).collect();
    let run = |fast: bool| -> Vec<Tensor> {
        let y = if fast {
            attention_block(xf.as_tensor(), xg.as_tensor(), params()).unwrap()
        } else {
            reference_attention_block(xf.as_tensor(), xg.as_tensor(), params()).unwrap()
        };
        let r = y.sin().unwrap().detach();
        let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let mut out = vec![y];
        out.extend(all.iter().map(|v| g.get(v.as_tensor()).unwrap().clone()));
        out
    };
    for isa in levels() {
        at(isa, || {
            let (fast, slow) = (run(true), run(false));
            for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
                let e = rel_err(a, b);
                assert!(
                    e <= RTOL,
                    "{isa}: attention block output/grad {i}: rel err {e}"
                );
            }
            // the dense layer: a batch of 5 (GEMM) and of 1 (dot products)
            for x in [&lx, &lx1] {
                let y = linear(
                    x.as_tensor(),
                    lw.as_tensor(),
                    Some(lb.as_tensor()),
                    Kernels::Fast,
                )
                .unwrap();
                let want = x
                    .as_tensor()
                    .matmul(&lw.as_tensor().t().unwrap())
                    .unwrap()
                    .broadcast_add(lb.as_tensor())
                    .unwrap();
                let e = rel_err(&y, &want);
                assert!(e <= RTOL, "{isa}: linear rel err {e}");
            }
        });
    }
}
