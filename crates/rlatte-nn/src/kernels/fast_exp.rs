//! A vectorisable f32 `exp` and the loops built on it: the softmax rows'
//! `exp(x − max)` with their sum ([`exp_shifted_sum`], [`max_of`]) and
//! ELU's `eˣ − 1` ([`elu_into`]).
//!
//! Cody–Waite reduction `x = n·ln 2 + r`, |r| ≤ ln 2 / 2, Cephes' degree-6
//! polynomial for `e^r` (relative error about 1e-7, like libm's `expf`), and
//! `2^n` built in the exponent bits. libm's scalar `expf` was most of the
//! fused softmax's and the fused ELU's time. The loops are plain Rust over
//! fixed-width lanes, compiled three times: with AVX-512F, with AVX2 + FMA
//! (chosen at run time, see [`crate::kernels::cpu_isa`]) and for the
//! baseline target.

use crate::kernels::CpuIsa;

const LANES: usize = 16;

#[inline(always)]
fn exp_one(x: f32) -> f32 {
    // below −87.3 the result is under f32's smallest normal: flush to 0;
    // above 88 it saturates at e^88 (the softmax only sees x ≤ 0)
    let xc = x.clamp(-87.3, 88.0);
    // n = round(x / ln 2) by the 1.5·2²³ trick: no call to `round`, and
    // the integer n sits in the low mantissa bits of t (a float-to-int
    // `as` cast would not vectorise: it saturates)
    let magic = 12_582_912.0f32;
    let t = xc * std::f32::consts::LOG2_E + magic;
    let n = t - magic;
    let ni = t.to_bits().wrapping_sub(magic.to_bits()) as i32;
    let r = xc - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let scale = f32::from_bits(((ni + 127) as u32) << 23);
    if x < -87.3 {
        0.0
    } else {
        e * scale
    }
}

#[inline(always)]
fn exp_sum_body(a: &mut [f32], m: f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = a.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (x, s) in c.iter_mut().zip(acc.iter_mut()) {
            *x = exp_one(*x - m);
            *s += *x;
        }
    }
    let mut tail = 0.0;
    for x in chunks.into_remainder() {
        *x = exp_one(*x - m);
        tail += *x;
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn max_body(a: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = a.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (x, s) in c.iter().zip(acc.iter_mut()) {
            *s = if *x > *s { *x } else { *s };
        }
    }
    rest.iter()
        .chain(acc.iter())
        .fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp_sum_avx512(a: &mut [f32], m: f32) -> f32 {
    exp_sum_body(a, m)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn max_avx512(a: &[f32]) -> f32 {
    max_body(a)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exp_sum_avx2(a: &mut [f32], m: f32) -> f32 {
    exp_sum_body(a, m)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn max_avx2(a: &[f32]) -> f32 {
    max_body(a)
}

/// The vector width to compile for: `isa` lowered to what the CPU has.
fn level(isa: CpuIsa) -> CpuIsa {
    isa.min(crate::kernels::detected_cpu_isa())
}

/// `a[i] = exp(a[i] − m)`; returns `Σ a[i]`.
pub(crate) fn exp_shifted_sum(a: &mut [f32], m: f32) -> f32 {
    exp_shifted_sum_at(crate::kernels::vector_isa(), a, m)
}

/// [`exp_shifted_sum`] at `isa` (lowered to what the CPU has).
pub(crate) fn exp_shifted_sum_at(isa: CpuIsa, a: &mut [f32], m: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match level(isa) {
        // SAFETY (both): the CPU has the features (`level`)
        CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { exp_sum_avx512(a, m) },
        CpuIsa::Avx2 => return unsafe { exp_sum_avx2(a, m) },
        CpuIsa::Portable => {}
    }
    let _ = isa;
    exp_sum_body(a, m)
}

/// The largest element (−∞ for an empty slice; NaN-free inputs).
pub(crate) fn max_of(a: &[f32]) -> f32 {
    max_of_at(crate::kernels::vector_isa(), a)
}

/// [`max_of`] at `isa` (lowered to what the CPU has).
pub(crate) fn max_of_at(isa: CpuIsa, a: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match level(isa) {
        // SAFETY (both): the CPU has the features (`level`)
        CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { max_avx512(a) },
        CpuIsa::Avx2 => return unsafe { max_avx2(a) },
        CpuIsa::Portable => {}
    }
    let _ = isa;
    max_body(a)
}

#[inline(always)]
fn elu_body(src: &[f32], dst: &mut [f32]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        // the exponential of min(x, 0) for every lane, then a select: no
        // branch in the loop; a NaN input stays NaN (it is not > 0)
        let neg = if x > 0.0 { 0.0 } else { x };
        let e = exp_one(neg) - 1.0;
        *d = if x > 0.0 { x } else { e };
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn elu_avx512(src: &[f32], dst: &mut [f32]) {
    elu_body(src, dst)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn elu_avx2(src: &[f32], dst: &mut [f32]) {
    elu_body(src, dst)
}

/// `dst[i] = elu(src[i])`: `x` for `x > 0`, `eˣ − 1` otherwise (α = 1), over
/// the shorter of the two slices. NaN stays NaN.
pub(crate) fn elu_into(src: &[f32], dst: &mut [f32]) {
    elu_into_at(crate::kernels::vector_isa(), src, dst)
}

/// [`elu_into`] at `isa` (lowered to what the CPU has).
pub(crate) fn elu_into_at(isa: CpuIsa, src: &[f32], dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    match level(isa) {
        // SAFETY (both): the CPU has the features (`level`)
        CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { elu_avx512(src, dst) },
        CpuIsa::Avx2 => return unsafe { elu_avx2(src, dst) },
        CpuIsa::Portable => {}
    }
    let _ = isa;
    elu_body(src, dst)
}

/// [`elu_into`] in place, through a small buffer on the stack (L1-resident),
/// for the dense op's fused epilogue.
pub(crate) fn elu_in_place(buf: &mut [f32]) {
    let isa = crate::kernels::vector_isa();
    let mut tmp = [0.0f32; 256];
    for c in buf.chunks_mut(tmp.len()) {
        let t = &mut tmp[..c.len()];
        t.copy_from_slice(c);
        elu_into_at(isa, t, c);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn matches_std_exp_to_a_few_ulp_and_flushes_underflow() {
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x = -90.0 + 178.0 * (i as f32) / 200_000.0;
            let got = super::exp_one(x) as f64;
            let want = (x as f64).exp();
            if x >= -87.3 {
                worst = worst.max(((got - want) / want).abs());
            } else {
                assert_eq!(got, 0.0, "{x}");
            }
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        let mut row: Vec<f32> = (0..37).map(|i| i as f32 * 0.25 - 3.0).collect();
        let m = super::max_of(&row);
        assert_eq!(m, 6.0);
        let z = super::exp_shifted_sum(&mut row, m);
        let want: f64 = (0..37).map(|i| ((i as f64) * 0.25 - 9.0).exp()).sum();
        assert!(((z as f64 - want) / want).abs() < 1e-6, "{z} vs {want}");
    }

    /// Every instruction-set level gives the portable results (the
    /// same arithmetic; a level the CPU lacks runs as the one it has).
    #[test]
    fn every_isa_level_agrees_with_the_portable_loop() {
        use crate::kernels::CpuIsa;
        let row: Vec<f32> = (0..203)
            .map(|i| ((i * 37) % 101) as f32 * 0.1 - 5.0)
            .collect();
        let mut want = row.clone();
        let m = super::max_body(&row);
        let z = super::exp_sum_body(&mut want, m);
        for isa in CpuIsa::ALL {
            assert_eq!(super::max_of_at(isa, &row), m, "{isa}");
            let mut got = row.clone();
            let zg = super::exp_shifted_sum_at(isa, &mut got, m);
            assert_eq!(got, want, "{isa}");
            assert!((zg - z).abs() <= 1e-6 * z, "{isa}: {zg} vs {z}");
        }
    }

    /// ELU against f64 `exp_m1` (absolute error at f32 rounding of 1, since
    /// `eˣ − 1` is formed in f32), the same bits at every level, `x` itself
    /// for positive inputs, −1 far below 0, and NaN kept.
    #[test]
    fn elu_matches_f64_and_every_isa_level_agrees() {
        use crate::kernels::CpuIsa;
        let src: Vec<f32> = (0..4001)
            .map(|i| -100.0 + 0.05 * i as f32)
            .chain([f32::NAN, 0.0, -0.0, 1e-30, -1e-30, f32::MIN_POSITIVE])
            .collect();
        let mut want = vec![0.0f32; src.len()];
        super::elu_body(&src, &mut want);
        for (&x, &y) in src.iter().zip(&want) {
            if x.is_nan() {
                assert!(y.is_nan());
            } else if x > 0.0 {
                assert_eq!(y, x);
            } else {
                let exact = (x as f64).exp_m1();
                assert!(
                    (y as f64 - exact).abs() <= 1.2e-7,
                    "elu({x}) = {y}, want {exact}"
                );
            }
        }
        assert_eq!(want[0], -1.0);
        for isa in CpuIsa::ALL {
            let mut got = vec![0.0f32; src.len()];
            super::elu_into_at(isa, &src, &mut got);
            let same = got
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{isa}");
        }
    }
}
