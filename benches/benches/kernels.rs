//! Benchmarks of the fast CPU conv kernels against candle's own conv2d, on
//! every conv shape of the `pixel` and `rlatte` encoders at batch 128 (84×84,
//! 3 stacked frames), forward and forward + backward; plus the machine's FP32
//! FMA peak (a register-only FMA loop on 1 and on all threads).
//!
//! Throughput is reported as "elements" = FLOPs (multiply-add = 2), so
//! criterion's `Gelem/s` reads as GFLOP/s. Forward + backward counts 3× the
//! forward FLOPs when the input gradient is computed and 2× when it is not.
//!
//! Run: `cargo bench -p rlatte-benches --bench kernels` (filter e.g. with
//! `-- conv_fwd/pixel_l2`). Set `RAYON_NUM_THREADS` to fix the thread count,
//! and `RLATTE_CPU_ISA=avx2` to run the AVX2 kernels (and the AVX2 FMA
//! peak) on an AVX-512 machine.

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use std::hint::black_box;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor, Var};
use criterion::{criterion_group, Criterion, Throughput};
use rlatte_nn::kernels::{
    conv2d, conv2d_flops, reference_conv2d, Compute, ConvParams, CpuIsa, Kernels,
};

type ConvFn = fn(&Tensor, &Tensor, Option<&Tensor>, ConvParams) -> candle_core::Result<Tensor>;

/// One conv layer of an encoder, as benchmarked.
struct Shape {
    name: &'static str,
    batch: usize,
    c_in: usize,
    hw: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    input_grad: bool,
    relu: bool,
}

const B: usize = 128;

const SHAPES: &[Shape] = &[
    // pixel encoder: 9→32 s2 at 84, then 3 × 32→32 s1 at 41, 39, 37
    Shape {
        name: "pixel_l1_9to32_s2_84",
        batch: B,
        c_in: 9,
        hw: 84,
        c_out: 32,
        k: 3,
        stride: 2,
        input_grad: false,
        relu: true,
    },
    Shape {
        name: "pixel_l2_32to32_s1_41",
        batch: B,
        c_in: 32,
        hw: 41,
        c_out: 32,
        k: 3,
        stride: 1,
        input_grad: true,
        relu: true,
    },
    Shape {
        name: "pixel_l3_32to32_s1_39",
        batch: B,
        c_in: 32,
        hw: 39,
        c_out: 32,
        k: 3,
        stride: 1,
        input_grad: true,
        relu: true,
    },
    Shape {
        name: "pixel_l4_32to32_s1_37",
        batch: B,
        c_in: 32,
        hw: 37,
        c_out: 32,
        k: 3,
        stride: 1,
        input_grad: true,
        relu: true,
    },
    // R-LAtte: shared per-frame p (3→10 s2, frames as batch 3B), first f/g layer
    // 30→32 at 41, and the 1×1 q/v/h convs at 35
    Shape {
        name: "rlatte_p_3to10_s2_84_b384",
        batch: 3 * B,
        c_in: 3,
        hw: 84,
        c_out: 10,
        k: 3,
        stride: 2,
        input_grad: false,
        relu: true,
    },
    Shape {
        name: "rlatte_f1_30to32_s1_41",
        batch: B,
        c_in: 30,
        hw: 41,
        c_out: 32,
        k: 3,
        stride: 1,
        input_grad: true,
        relu: true,
    },
    Shape {
        name: "rlatte_1x1_32to32_35",
        batch: B,
        c_in: 32,
        hw: 35,
        c_out: 32,
        k: 1,
        stride: 1,
        input_grad: true,
        relu: false,
    },
];

fn tensors(s: &Shape) -> (Var, Var, Var) {
    let dev = Device::Cpu;
    let x = Var::randn(0f32, 1.0, (s.batch, s.c_in, s.hw, s.hw), &dev).unwrap();
    let w = Var::randn(0f32, 0.1, (s.c_out, s.c_in, s.k, s.k), &dev).unwrap();
    let b = Var::randn(0f32, 0.1, s.c_out, &dev).unwrap();
    (x, w, b)
}

fn bench_convs(c: &mut Criterion) {
    for s in SHAPES {
        let flops = conv2d_flops(s.batch, s.c_in, s.hw, s.hw, s.c_out, s.k, s.stride, 0).unwrap();
        let p = ConvParams {
            stride: s.stride,
            padding: 0,
            relu: s.relu,
            input_grad: s.input_grad,
            compute: Compute::F32,
        };
        let (x, w, b) = tensors(s);
        // ours with the direct kernels (where they apply), ours with
        // Winograd for the 3×3 stride-1 shapes, ours with im2col + sgemm
        // only, bf16, and candle's own conv2d
        let impls: [(&str, ConvFn, Compute); 5] = [
            ("ours", conv2d, Compute::F32),
            (
                "ours_winograd",
                conv2d,
                Compute::F32.with_kernels(Kernels::Winograd),
            ),
            (
                "ours_im2col",
                conv2d,
                Compute::F32.with_kernels(Kernels::Im2col),
            ),
            ("ours_bf16", conv2d, Compute::BF16),
            ("candle", reference_conv2d, Compute::F32),
        ];

        let mut g = c.benchmark_group(format!("conv_fwd/{}", s.name));
        g.sample_size(10)
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(3));
        g.throughput(Throughput::Elements(flops as u64));
        for (name, f, compute) in impls {
            let p = ConvParams { compute, ..p };
            // the forward alone: the input is a plain tensor, nothing is recorded
            let xt = x.as_tensor().detach();
            let wt = w.as_tensor().detach();
            let bt = b.as_tensor().detach();
            g.bench_function(name, |bch| {
                bch.iter(|| black_box(f(&xt, &wt, Some(&bt), p).unwrap()))
            });
        }
        g.finish();

        let mut g = c.benchmark_group(format!("conv_fwdbwd/{}", s.name));
        g.sample_size(10)
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(4));
        let passes = if s.input_grad { 3.0 } else { 2.0 };
        g.throughput(Throughput::Elements((passes * flops) as u64));
        for (name, f, compute) in impls {
            let p = ConvParams { compute, ..p };
            g.bench_function(name, |bch| {
                bch.iter(|| {
                    let y = f(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()), p).unwrap();
                    black_box(y.backward().unwrap())
                })
            });
        }
        g.finish();
    }
}

/// Vector FMAs of one call of an FMA loop (rounded down to a whole number
/// of passes over its accumulators).
const FMA_ITERS: usize = 1 << 22;

/// Accumulators of the AVX2 FMA loop: enough independent chains to cover
/// the FMA latency on two ports (4 cycles × 2), and with the two constants
/// within AVX2's 16 `ymm` registers. (16 accumulators did not fit: the
/// compiler kept two of them on the stack, a load and a store in their
/// chains, and the "peak" read about 30 % low.)
const AVX2_ACC: usize = 12;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_loop_avx512(seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(seed); 16];
    let a = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    for _ in 0..FMA_ITERS / 16 {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for v in acc {
        s = _mm512_add_ps(s, v);
    }
    _mm512_reduce_add_ps(s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_loop_avx2(seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(seed); AVX2_ACC];
    let a = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    for _ in 0..FMA_ITERS / AVX2_ACC {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut out = [0f32; 8];
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    // SAFETY: `out` holds 8 f32, the width of one __m256.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out.iter().sum()
}

/// An FMA loop: its instruction set, the function, and its FLOPs per call.
type FmaKernel = (&'static str, fn(f32) -> f32, f64);

/// The widest FMA loop this CPU runs at the kernels' instruction-set level
/// (`RLATTE_CPU_ISA` caps it).
fn fma_kernel() -> Option<FmaKernel> {
    #[cfg(target_arch = "x86_64")]
    {
        let level = rlatte_nn::kernels::cpu_isa();
        if level >= CpuIsa::Avx512 && is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was detected at run time.
            return Some((
                "avx512",
                |s| unsafe { fma_loop_avx512(s) },
                (FMA_ITERS * 16 * 2) as f64,
            ));
        }
        if level >= CpuIsa::Avx2
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
        {
            // SAFETY: the features were detected at run time.
            return Some((
                "avx2",
                |s| unsafe { fma_loop_avx2(s) },
                (FMA_ITERS / AVX2_ACC * AVX2_ACC * 8 * 2) as f64,
            ));
        }
    }
    None
}

fn bench_fma_peak(c: &mut Criterion) {
    let Some((isa, kernel, flops)) = fma_kernel() else {
        return;
    };
    let threads_all = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut g = c.benchmark_group(format!("fma_peak_{isa}"));
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for threads in [1, threads_all] {
        g.throughput(Throughput::Elements((flops * threads as f64) as u64));
        g.bench_function(format!("threads_{threads}"), |bch| {
            bch.iter_custom(|iters| {
                let start = Instant::now();
                std::thread::scope(|sc| {
                    for t in 0..threads {
                        sc.spawn(move || {
                            for i in 0..iters {
                                black_box(kernel(black_box((t as u64 + i) as f32 * 1e-3)));
                            }
                        });
                    }
                });
                start.elapsed()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_fma_peak, bench_convs);
fn main() {
    if let Err(e) = rlatte_nn::kernels::cpu_isa_env_cap() {
        eprintln!("{e}");
        std::process::exit(2);
    }
    eprintln!(
        "instruction set: {} (detected {}), convs: {}",
        rlatte_nn::kernels::cpu_isa(),
        rlatte_nn::kernels::detected_cpu_isa(),
        rlatte_nn::kernels::kernels_in_use(Compute::F32).isa
    );
    // as the `rlatte` CLI does; RLATTE_DEFAULT_MALLOC=1 keeps glibc's defaults (A/B)
    if std::env::var_os("RLATTE_DEFAULT_MALLOC").is_none() {
        rlatte_nn::allocator::keep_freed_memory();
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
