//! Direct ("implicit GEMM") convolution for unpadded convolutions of stride
//! 1 and 2: every K×K layer (K > 1) of our encoders, in AVX-512 (16-lane
//! `zmm`) and AVX2 + FMA (8-lane `ymm`) versions that share one tiling code,
//! generic over the vector width ([`imp::Lanes`]). Stride 2 (the first
//! layers) runs as stride 1 on the input split into its four (row, column)
//! parity phases; its backward gives the weight and bias gradients only (the
//! first layer needs no input gradient; when one is asked for, `conv_cpu`
//! adds it from the im2col path).
//!
//! No im2col and no col2im. The trick: index each output position by its
//! *input*-row-major address `p = oy·W + ox` ("wide" positions). Then the tap
//! `(ky, kx)` of every output reads the input at `p + ky·W + kx`, a constant
//! offset, so a run of consecutive wide positions is one unaligned vector
//! load from the input channel. Wide positions with `ox ≥ OW` are computed
//! and thrown away (2/W of the work). Only wide positions
//! `p < P = (OH−1)·W + OW` are computed, which keeps every read inside its
//! channel.
//!
//! Three kernels share that trick:
//! - **forward** (and the input gradient, which is the same kernel on the
//!   front-padded output gradient with negated taps): tiles of NO output
//!   channels × NU vectors of positions held in NO·NU accumulators; per
//!   (input channel, tap) NU vector loads of the input and NO broadcasts of
//!   the weights feed NO·NU FMAs. AVX-512: 8 × 3 vectors of 16 (24 of the 32
//!   `zmm`); AVX2: 6 × 2 vectors of 8 (12 of the 16 `ymm`, plus 2 input
//!   vectors and a broadcast: 15, so that nothing is spilled). Channels
//!   are split into blocks of at most NO, as even as possible.
//! - **weight gradient**: tiles of DW_NO output channels × DW_NM (input
//!   channel, tap) pairs; per vector of positions DW_NO + DW_NM loads feed
//!   DW_NO·DW_NM FMAs; one horizontal sum per accumulator and sample.
//!   AVX-512: 4 × 6; AVX2: 3 × 4 (12 accumulators, 3 gradient vectors, 1
//!   input vector: all 16 `ymm`).
//!
//! The input gradient and the weight gradient read the output gradient from
//! one per-sample buffer `G[o, PAD + p]` (ReLU mask applied, zeros at the
//! thrown-away positions and in a front pad of `PAD = (K−1)·W + (K−1)`), built
//! in one pass that also sums the bias gradient.
//!
//! [`supports`] sends 1×1 convolutions to the sgemm path, which is faster
//! for them.
//!
//! Everything here needs AVX2 + FMA at least: every entry point takes the
//! [`CpuIsa`] to run at (lowered to what the CPU has, so never beyond it),
//! and callers fall back to the im2col path below [`CpuIsa::Avx2`].

use super::isa::CpuIsa;

#[cfg(all(test, target_arch = "x86_64"))]
use imp::deinterleave as imp_deinterleave;
#[cfg(target_arch = "x86_64")]
pub(crate) use imp::{backward, deinterleave, forward, staged_sample};

/// A 1×1 convolution of one sample on one thread:
/// `out[o·n + p] = bias[o] + Σ_c wt[c·c_out + o] · x[c·n + p]` (`bias` empty:
/// none), for `x: [c_in, n]`, `wt: [c_in, c_out]` (the weight transposed),
/// `out: [c_out, n]`. The forward tile of the direct kernels with one tap
/// (no packing, unlike a GEMM call on such small matrices) at AVX2 or
/// AVX-512 (`isa`, lowered to what the CPU has); an sgemm otherwise.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pointwise(
    isa: CpuIsa,
    wt: &[f32],
    c_in: usize,
    c_out: usize,
    bias: &[f32],
    x: &[f32],
    n: usize,
    out: &mut [f32],
) {
    assert!(wt.len() == c_in * c_out && x.len() == c_in * n && out.len() == c_out * n);
    assert!(bias.is_empty() || bias.len() == c_out);
    #[cfg(target_arch = "x86_64")]
    if imp::pointwise(isa, wt, c_in, c_out, bias, x, n, out) {
        return;
    }
    let _ = isa;
    use super::sgemm::{sgemm, MatRef};
    sgemm(
        out,
        MatRef::row_major(wt, c_in, c_out).t(),
        MatRef::row_major(x, c_in, n),
        false,
        gemm::Parallelism::None,
    );
    if !bias.is_empty() {
        for (row, &b) in out.chunks_exact_mut(n).zip(bias) {
            row.iter_mut().for_each(|v| *v += b);
        }
    }
}

/// Whether the direct kernels can run here: x86-64 with AVX2 + FMA or
/// better at the instruction-set level in force ([`super::cpu_isa`]). A
/// convolution built with [`super::Kernels::Fast`] runs them where they fit
/// its geometry.
pub fn direct_kernels_available() -> bool {
    runs_at(super::isa::vector_isa())
}

/// Whether the direct kernels run at `isa` on this CPU (x86-64, AVX2 + FMA
/// or better, at `isa` and on the CPU).
fn runs_at(isa: CpuIsa) -> bool {
    cfg!(target_arch = "x86_64") && isa.min(super::isa::detected_cpu_isa()) >= CpuIsa::Avx2
}

/// Whether the direct forward runs for `g` at `isa`: a K×K kernel with
/// K > 1, stride 1 or 2, no padding, and AVX2 + FMA or better (the caller
/// checks that its [`super::Kernels`] allow them).
/// A 1×1 convolution is already a plain GEMM on the NCHW sample, which the
/// sgemm path runs faster (measured side by side in
/// `benches/benches/kernels.rs`). So is a deep layer with few output
/// positions ([`prefers_gemm`]).
pub(crate) fn supports(g: &super::im2col::ConvGeom, isa: CpuIsa) -> bool {
    g.k > 1 && (g.stride == 1 || g.stride == 2) && g.pad == 0 && !prefers_gemm(g) && runs_at(isa)
}

/// A layer the direct kernels are not made for: under 64 output positions
/// per sample over a patch of at least 1,024 inputs (Dreamer's 64→128 and
/// 128→256 encoder layers, 6×6 and 2×2 outputs). The tiles of the direct
/// kernels run along output positions, so with so few of them most of each
/// tile is idle; the im2col path, with several samples per GEMM, runs such
/// layers several times faster (docs/benchmarks.md, "Dreamer").
pub(crate) fn prefers_gemm(g: &super::im2col::ConvGeom) -> bool {
    g.out_hw() < 64 && g.kdim() >= 1024
}

// Each kernel is one unsafe region: its `# Safety` section states the
// contract, and the pointer arithmetic inside is what the contract covers.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_op_in_unsafe_fn)]
mod imp {
    use std::arch::x86_64::*;

    use rayon::prelude::*;

    use super::super::conv_cpu::{ConvGrads, GradMask};
    use super::super::im2col::ConvGeom;
    use super::super::isa::{self, CpuIsa};
    use super::super::{InputElem, SendPtr};

    /// One vector width of the tap kernels: its lanes, its tile sizes, the
    /// few vector operations the shared tiles are written in, and its tile
    /// entry points (compiled with its target features).
    ///
    /// # Safety
    /// Every `unsafe fn` here needs the CPU features of the implementation
    /// (AVX-512F for [`Avx512`], AVX2 + FMA for [`Avx2`]); pointers must be
    /// valid for the lanes read or written.
    pub(super) trait Lanes: Copy {
        /// A vector of [`Self::N`] f32.
        type V: Copy;
        /// A lane mask for masked loads.
        type Mask: Copy;
        /// The level these kernels need.
        const ISA: CpuIsa;
        /// f32 lanes per vector.
        const N: usize;
        /// Output channels per forward tile.
        const NO: usize;
        /// Position vectors per forward tile.
        const NU: usize;
        /// Output channels per weight-gradient tile.
        const DW_NO: usize;
        /// (input channel, tap) pairs per weight-gradient tile.
        const DW_NM: usize;
        /// The weight-gradient loop masks every step (AVX-512: free) rather
        /// than running whole vectors and one masked tail (AVX2, whose masked
        /// loads cost more). With 24 accumulators, a separate tail made the
        /// compiler store them all on every step.
        const DW_MASK_EVERY_STEP: bool;
        /// All lanes zero.
        unsafe fn zero() -> Self::V;
        /// All lanes `x`.
        unsafe fn splat(x: f32) -> Self::V;
        /// `N` lanes from `p` (unaligned).
        unsafe fn load(p: *const f32) -> Self::V;
        /// The mask of lanes `l < n` (all for `n ≥ N`, none for 0).
        unsafe fn prefix(n: usize) -> Self::Mask;
        /// The lanes of `m` from `p`, zero elsewhere (others not read).
        unsafe fn load_masked(p: *const f32, m: Self::Mask) -> Self::V;
        /// `a · b + c`, fused.
        unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        /// `max(v, 0)`.
        unsafe fn relu(v: Self::V) -> Self::V;
        /// Stores the lanes whose bit is set in `bits` (others not written).
        unsafe fn store_bits(p: *mut f32, bits: u32, v: Self::V);
        /// The sum of the lanes.
        unsafe fn sum(v: Self::V) -> f32;
        /// [`tap_tile`] for `nj ≤ NO` output channels, `full`: every
        /// position of the tile is below `op.positions`.
        unsafe fn tap_tile_dyn(op: &TapConv<'_>, j0: usize, nj: usize, p0: usize, full: bool);
        /// [`dw_tile`] for `nj ≤ DW_NO`, `nm ≤ DW_NM`.
        unsafe fn dw_tile_dyn(
            op: &DwConv<'_>,
            dw: &mut [f32],
            o0: usize,
            nj: usize,
            m0: usize,
            nm: usize,
        );
    }

    /// The 16-lane AVX-512F kernels.
    #[derive(Clone, Copy)]
    pub(super) struct Avx512;

    /// The 8-lane AVX2 + FMA kernels.
    #[derive(Clone, Copy)]
    pub(super) struct Avx2;

    /// The mask of lanes `[a, b)` (`a ≤ b ≤ 32`).
    #[inline(always)]
    fn lanes(a: usize, b: usize) -> u32 {
        ((1u64 << b) - (1u64 << a)) as u32
    }

    impl Lanes for Avx512 {
        type V = __m512;
        type Mask = u16;
        const ISA: CpuIsa = CpuIsa::Avx512;
        const N: usize = 16;
        const NO: usize = 8;
        const NU: usize = 3;
        const DW_NO: usize = 4;
        const DW_NM: usize = 6;
        const DW_MASK_EVERY_STEP: bool = true;
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            _mm512_setzero_ps()
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            _mm512_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            _mm512_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn prefix(n: usize) -> u16 {
            lanes(0, n.min(16)) as u16
        }
        #[inline(always)]
        unsafe fn load_masked(p: *const f32, m: u16) -> __m512 {
            _mm512_maskz_loadu_ps(m, p)
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_fmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn relu(v: __m512) -> __m512 {
            _mm512_max_ps(v, _mm512_setzero_ps())
        }
        #[inline(always)]
        unsafe fn store_bits(p: *mut f32, bits: u32, v: __m512) {
            _mm512_mask_storeu_ps(p, bits as u16, v)
        }
        #[inline(always)]
        unsafe fn sum(v: __m512) -> f32 {
            _mm512_reduce_add_ps(v)
        }
        #[inline]
        unsafe fn tap_tile_dyn(op: &TapConv<'_>, j0: usize, nj: usize, p0: usize, full: bool) {
            tap_tile_avx512(op, j0, nj, p0, full)
        }
        #[inline]
        unsafe fn dw_tile_dyn(
            op: &DwConv<'_>,
            dw: &mut [f32],
            o0: usize,
            nj: usize,
            m0: usize,
            nm: usize,
        ) {
            dw_tile_avx512(op, dw, o0, nj, m0, nm)
        }
    }

    impl Lanes for Avx2 {
        type V = __m256;
        type Mask = __m256i;
        const ISA: CpuIsa = CpuIsa::Avx2;
        const N: usize = 8;
        // 6 × 2 accumulators, the two position vectors and the broadcast
        // weight: 15 of the 16 ymm registers. (4 × 3 needed all 16, and
        // the compiler kept one accumulator on the stack: a store and a
        // reload on every tap, in the loop-carried chain.)
        const NO: usize = 6;
        const NU: usize = 2;
        const DW_NO: usize = 3;
        const DW_NM: usize = 4;
        const DW_MASK_EVERY_STEP: bool = false;
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            _mm256_setzero_ps()
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            _mm256_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            _mm256_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn prefix(n: usize) -> __m256i {
            let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), idx)
        }
        #[inline(always)]
        unsafe fn load_masked(p: *const f32, m: __m256i) -> __m256 {
            _mm256_maskload_ps(p, m)
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
            _mm256_fmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn relu(v: __m256) -> __m256 {
            _mm256_max_ps(v, _mm256_setzero_ps())
        }
        #[inline(always)]
        unsafe fn store_bits(p: *mut f32, bits: u32, v: __m256) {
            let bits = bits & 0xff;
            if bits == 0xff {
                _mm256_storeu_ps(p, v);
            } else if bits != 0 {
                let sel = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
                let m = _mm256_and_si256(_mm256_set1_epi32(bits as i32), sel);
                _mm256_maskstore_ps(p, _mm256_cmpeq_epi32(m, sel), v);
            }
        }
        #[inline(always)]
        unsafe fn sum(v: __m256) -> f32 {
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
            _mm_cvtss_f32(s)
        }
        #[inline]
        unsafe fn tap_tile_dyn(op: &TapConv<'_>, j0: usize, nj: usize, p0: usize, full: bool) {
            tap_tile_avx2(op, j0, nj, p0, full)
        }
        #[inline]
        unsafe fn dw_tile_dyn(
            op: &DwConv<'_>,
            dw: &mut [f32],
            o0: usize,
            nj: usize,
            m0: usize,
            nm: usize,
        ) {
            dw_tile_avx2(op, dw, o0, nj, m0, nm)
        }
    }

    /// Derived sizes of one unpadded convolution of stride 1 or 2.
    ///
    /// Stride 2 runs on the input split into its four (row, column) parity
    /// phases, each `⌈H/2⌉ × ⌈W/2⌉`: tap (ky, kx) of output (oy, ox) reads
    /// phase (ky mod 2, kx mod 2) at (oy + ky/2, ox + kx/2), so in the
    /// phases the stride-2 convolution is a stride-1 one again.
    #[derive(Clone, Copy)]
    struct Wide {
        /// Row stride of the (phase) input and of the wide positions.
        row: usize,
        /// Positions per (phase) input channel.
        hw: usize,
        /// Computed wide positions: (OH−1)·row + OW.
        p: usize,
        /// Taps per input channel (K·K).
        taps: usize,
        /// Front pad of the gradient buffer: (K−1)·W + (K−1) (stride 1; the
        /// input gradient reads before the first position), 0 for stride 2.
        pad: usize,
        /// Parity phases per input channel: 1 (stride 1) or 4 (stride 2).
        phases: usize,
    }

    impl Wide {
        fn new(g: &ConvGeom) -> Self {
            if g.stride == 2 {
                let (h2, w2) = (g.h.div_ceil(2), g.w.div_ceil(2));
                Self {
                    row: w2,
                    hw: h2 * w2,
                    p: (g.oh - 1) * w2 + g.ow,
                    taps: g.k * g.k,
                    pad: 0,
                    phases: 4,
                }
            } else {
                Self {
                    row: g.w,
                    hw: g.h * g.w,
                    p: (g.oh - 1) * g.w + g.ow,
                    taps: g.k * g.k,
                    pad: (g.k - 1) * g.w + (g.k - 1),
                    phases: 1,
                }
            }
        }

        /// Element offset of input entry k = c·T + t (channel c, tap t =
        /// ky·K + kx) from the start of a sample's (phase-split) input.
        fn entries(&self, g: &ConvGeom) -> Vec<usize> {
            let mut e = Vec::with_capacity(g.c_in * self.taps);
            for c in 0..g.c_in {
                for ky in 0..g.k {
                    for kx in 0..g.k {
                        e.push(if self.phases == 4 {
                            let phase = (ky % 2) * 2 + kx % 2;
                            (c * 4 + phase) * self.hw + (ky / 2) * self.row + kx / 2
                        } else {
                            c * self.hw + ky * self.row + kx
                        });
                    }
                }
            }
            e
        }

        /// Elements of one sample's (phase-split) input.
        fn in_len(&self, g: &ConvGeom) -> usize {
            g.c_in * self.phases * self.hw
        }

        /// Splits one stride-2 input sample `[C, H, W]` into its parity
        /// phases `[C][4][⌈H/2⌉·⌈W/2⌉]` (zero where H or W is odd).
        fn split_phases<T: InputElem>(&self, isa: CpuIsa, g: &ConvGeom, x: &[T], out: &mut [f32]) {
            let (h2, w2) = (self.hw / self.row, self.row);
            for c in 0..g.c_in {
                let xc = &x[c * g.h * g.w..(c + 1) * g.h * g.w];
                let oc = &mut out[c * 4 * self.hw..(c + 1) * 4 * self.hw];
                for ry in 0..2 {
                    // phases (ry, 0) and (ry, 1) side by side
                    let (even, odd) =
                        oc[ry * 2 * self.hw..(ry * 2 + 2) * self.hw].split_at_mut(self.hw);
                    for i in 0..h2 {
                        let (e, o) = (
                            &mut even[i * w2..(i + 1) * w2],
                            &mut odd[i * w2..(i + 1) * w2],
                        );
                        let y = 2 * i + ry;
                        if y >= g.h {
                            e.fill(0.0);
                            o.fill(0.0);
                            continue;
                        }
                        // one pass over the row, de-interleaving column pairs
                        let srow = &xc[y * g.w..(y + 1) * g.w];
                        deinterleave(isa, srow, e, o);
                    }
                }
            }
        }

        /// Length of one channel of the padded gradient buffer.
        fn gstride(&self) -> usize {
            self.pad + self.hw
        }
    }

    /// `e[j] = src[2j]`, `o[j] = src[2j + 1]` (zero past the end of `src`)
    /// for `j < e.len() = o.len() = ⌈src.len() / 2⌉`: vector permutes (f32,
    /// and u8 converted on the way) at AVX-512 (u8: with BW) and AVX2, scalar
    /// code for what they leave.
    pub(crate) fn deinterleave<T: InputElem>(isa: CpuIsa, src: &[T], e: &mut [f32], o: &mut [f32]) {
        assert!(e.len() == src.len().div_ceil(2) && o.len() == e.len());
        let isa = at(isa);
        // SAFETY (all four): the level is lowered to what the CPU has, BW
        // checked for the AVX-512 u8 kernel; the lengths are asserted above.
        let done = if let Some(s) = T::as_f32(src) {
            match isa {
                CpuIsa::Portable => 0,
                CpuIsa::Avx2 => unsafe { deinterleave_f32_avx2(s, e, o) },
                _ => unsafe { deinterleave_f32(s, e, o) },
            }
        } else if let Some(s) = T::as_u8(src) {
            if isa::has_avx512bw(isa) {
                unsafe { deinterleave_u8(s, e, o) }
            } else if isa >= CpuIsa::Avx2 {
                unsafe { deinterleave_u8_avx2(s, e, o) }
            } else {
                0
            }
        } else {
            0
        };
        if done >= src.len() {
            return;
        }
        // the rest (`done` is even)
        let (src, e, o) = (&src[done..], &mut e[done / 2..], &mut o[done / 2..]);
        let pairs = src.chunks_exact(2);
        let tail = pairs.remainder();
        for ((pe, po), p) in e.iter_mut().zip(o.iter_mut()).zip(pairs) {
            *pe = p[0].into();
            *po = p[1].into();
        }
        if let [last] = tail {
            // odd width: the last column has no odd partner
            e[e.len() - 1] = (*last).into();
            o[o.len() - 1] = 0.0;
        }
    }

    /// The even and odd lanes of 32 consecutive values `(lo, hi)`.
    ///
    /// # Safety
    /// AVX-512F available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn split_even_odd(lo: __m512, hi: __m512) -> (__m512, __m512) {
        let even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
        let odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
        (
            _mm512_permutex2var_ps(lo, even, hi),
            _mm512_permutex2var_ps(lo, odd, hi),
        )
    }

    /// A lane mask for the 16 positions starting at `p` of `n`.
    #[inline(always)]
    fn lane_mask(p: usize, n: usize) -> u16 {
        lanes(0, n.saturating_sub(p).min(16)) as u16
    }

    /// [`deinterleave`] of f32, all of `src`; returns `src.len()`.
    ///
    /// # Safety
    /// AVX-512F; `e` and `o` of `⌈src.len() / 2⌉`.
    #[target_feature(enable = "avx512f")]
    unsafe fn deinterleave_f32(src: &[f32], e: &mut [f32], o: &mut [f32]) -> usize {
        let n = src.len();
        let mut x = 0;
        while x < n {
            let (m_lo, m_hi) = (lane_mask(x, n), lane_mask(x + 16, n));
            let m_out = lane_mask(x / 2, e.len());
            let lo = _mm512_maskz_loadu_ps(m_lo, src.as_ptr().add(x));
            let hi = _mm512_maskz_loadu_ps(m_hi, src.as_ptr().add(x + 16));
            let (ev, od) = split_even_odd(lo, hi);
            _mm512_mask_storeu_ps(e.as_mut_ptr().add(x / 2), m_out, ev);
            _mm512_mask_storeu_ps(o.as_mut_ptr().add(x / 2), m_out, od);
            x += 32;
        }
        n
    }

    /// [`deinterleave`] of u8 converted to f32, all of `src`; returns
    /// `src.len()`.
    ///
    /// # Safety
    /// AVX-512F and BW; `e` and `o` of `⌈src.len() / 2⌉`.
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn deinterleave_u8(src: &[u8], e: &mut [f32], o: &mut [f32]) -> usize {
        let n = src.len();
        let mut x = 0;
        while x < n {
            let (m_lo, m_hi) = (lane_mask(x, n), lane_mask(x + 16, n));
            let m_out = lane_mask(x / 2, e.len());
            let lo = _mm_maskz_loadu_epi8(m_lo, src.as_ptr().add(x).cast());
            let hi = _mm_maskz_loadu_epi8(m_hi, src.as_ptr().add(x + 16).cast());
            let lo = _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(lo));
            let hi = _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(hi));
            let (ev, od) = split_even_odd(lo, hi);
            _mm512_mask_storeu_ps(e.as_mut_ptr().add(x / 2), m_out, ev);
            _mm512_mask_storeu_ps(o.as_mut_ptr().add(x / 2), m_out, od);
            x += 32;
        }
        n
    }

    /// The even and odd lanes of 16 consecutive values `(lo, hi)`.
    ///
    /// # Safety
    /// AVX2 available.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn split_even_odd8(lo: __m256, hi: __m256) -> (__m256, __m256) {
        // per 128-bit lane: (lo0 lo2 hi0 hi2 | lo4 lo6 hi4 hi6), then the
        // 64-bit pairs reordered 0, 2, 1, 3
        let ev = _mm256_shuffle_ps::<0b10_00_10_00>(lo, hi);
        let od = _mm256_shuffle_ps::<0b11_01_11_01>(lo, hi);
        let fix = |v: __m256| {
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)))
        };
        (fix(ev), fix(od))
    }

    /// [`deinterleave`] of f32 in whole runs of 16; returns the elements of
    /// `src` done (a multiple of 16).
    ///
    /// # Safety
    /// AVX2; `e` and `o` of `⌈src.len() / 2⌉`.
    #[target_feature(enable = "avx2")]
    unsafe fn deinterleave_f32_avx2(src: &[f32], e: &mut [f32], o: &mut [f32]) -> usize {
        let n = src.len() / 16 * 16;
        let mut x = 0;
        while x < n {
            let lo = _mm256_loadu_ps(src.as_ptr().add(x));
            let hi = _mm256_loadu_ps(src.as_ptr().add(x + 8));
            let (ev, od) = split_even_odd8(lo, hi);
            _mm256_storeu_ps(e.as_mut_ptr().add(x / 2), ev);
            _mm256_storeu_ps(o.as_mut_ptr().add(x / 2), od);
            x += 16;
        }
        n
    }

    /// [`deinterleave`] of u8 converted to f32, in whole runs of 16;
    /// returns the elements of `src` done (a multiple of 16).
    ///
    /// # Safety
    /// AVX2; `e` and `o` of `⌈src.len() / 2⌉`.
    #[target_feature(enable = "avx2")]
    unsafe fn deinterleave_u8_avx2(src: &[u8], e: &mut [f32], o: &mut [f32]) -> usize {
        let n = src.len() / 16 * 16;
        let mut x = 0;
        while x < n {
            let bytes = _mm_loadu_si128(src.as_ptr().add(x).cast());
            let lo = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(bytes));
            let hi = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128::<8>(bytes)));
            let (ev, od) = split_even_odd8(lo, hi);
            _mm256_storeu_ps(e.as_mut_ptr().add(x / 2), ev);
            _mm256_storeu_ps(o.as_mut_ptr().add(x / 2), od);
            x += 16;
        }
        n
    }

    /// The operands of one run of [`tap_tile`] over all positions.
    pub(super) struct TapConv<'a> {
        /// The input; entry k reads `inp[entries[k] + p]`.
        inp: *const f32,
        entries: &'a [usize],
        /// Weights `[entries][j_total]` packed by [`pack_blocks`] for the
        /// tiles' channel blocks.
        wt: &'a [f32],
        j_total: usize,
        /// Per-output-channel bias, or empty.
        bias: &'a [f32],
        relu: bool,
        /// Output rows `ostride` apart, `positions` computed per row.
        out: SendPtr,
        ostride: usize,
        positions: usize,
        /// Write only the valid outputs, compactly: wide position
        /// `p = oy·row + ox` goes to `oy·ow + ox` when `ox < ow` and nowhere
        /// otherwise (`None`: every position is written at `p`). Needs
        /// `row ≥ 16`, so one vector of positions spans at most two rows.
        compact: Option<Compact>,
    }

    /// Row geometry of [`TapConv::compact`].
    #[derive(Clone, Copy)]
    struct Compact {
        row: usize,
        ow: usize,
    }

    /// Where the `S::N` wide positions from `ps` go in the compact output:
    /// lanes of row `ps / row` at offset `off1` (mask `m1`), lanes of the
    /// next row at offset `off2` (mask `m2`, lane l written at `off2 + l`).
    #[inline(always)]
    fn compact_split<S: Lanes>(c: Compact, ps: usize, valid: u32) -> (usize, u32, isize, u32) {
        let (r0, x0) = (ps / c.row, ps % c.row);
        let m1 = if x0 < c.ow {
            lanes(0, (c.ow - x0).min(S::N))
        } else {
            0
        };
        let d = c.row - x0;
        let m2 = if d < S::N {
            lanes(d, (d + c.ow).min(S::N))
        } else {
            0
        };
        let off2 = ((r0 + 1) * c.ow) as isize - d as isize;
        (r0 * c.ow + x0, m1 & valid, off2, m2 & valid)
    }

    /// `out[j, p] = relu?(bias[j] + Σ_k wt[k][j] · inp[entries[k] + p])`
    /// for `j ∈ [j0, j0 + NJ)`, `p ∈ [p0, p0 + NU·N)` (masked at
    /// `positions` unless `FULL`: then the whole tile lies below it).
    ///
    /// # Safety
    /// The CPU features of `S`; every unmasked read and write must be in
    /// bounds of the buffers `op` points to.
    #[inline(always)]
    unsafe fn tap_tile<S: Lanes, const NJ: usize, const NU: usize, const FULL: bool>(
        op: &TapConv<'_>,
        j0: usize,
        p0: usize,
    ) {
        let counts: [usize; NU] =
            std::array::from_fn(|u| op.positions.saturating_sub(p0 + S::N * u));
        let masks: [S::Mask; NU] = std::array::from_fn(|u| S::prefix(counts[u]));
        let mut acc = [[S::zero(); NU]; NJ];
        if !op.bias.is_empty() {
            for (j, row) in acc.iter_mut().enumerate() {
                let b = S::splat(op.bias[j0 + j]);
                *row = [b; NU];
            }
        }
        let x0 = op.inp.add(p0);
        // this block's weights: `[entries][NJ]` from `entries · j0`
        let mut wp = op.wt.as_ptr().add(op.entries.len() * j0);
        for &e in op.entries {
            let xs = x0.add(e);
            let mut xv = [S::zero(); NU];
            for u in 0..NU {
                xv[u] = if FULL {
                    S::load(xs.add(S::N * u))
                } else {
                    S::load_masked(xs.add(S::N * u), masks[u])
                };
            }
            for (j, row) in acc.iter_mut().enumerate() {
                let wb = S::splat(*wp.add(j));
                for u in 0..NU {
                    row[u] = S::fmadd(xv[u], wb, row[u]);
                }
            }
            wp = wp.add(NJ);
        }
        let split: [(usize, u32, isize, u32); NU] = std::array::from_fn(|u| {
            let valid = lanes(0, counts[u].min(S::N));
            match op.compact {
                Some(c) => compact_split::<S>(c, p0 + S::N * u, valid),
                None => (p0 + S::N * u, valid, 0, 0),
            }
        });
        for (j, row) in acc.iter().enumerate() {
            let o = op.out.0.add((j0 + j) * op.ostride);
            for u in 0..NU {
                let v = if op.relu { S::relu(row[u]) } else { row[u] };
                let (off1, m1, off2, m2) = split[u];
                // a base with no lanes to write may lie past the row: formed
                // with wrapping arithmetic and never dereferenced
                S::store_bits(o.wrapping_add(off1), m1, v);
                if m2 != 0 {
                    // lane l lands at off2 + l ≥ 0 (l ≥ the row break):
                    // the base itself may lie before the row, so it is
                    // formed with wrapping arithmetic and never read
                    S::store_bits(o.wrapping_offset(off2), m2, v);
                }
            }
        }
    }

    /// [`tap_tile`] of `$s` with `$nu` position vectors for a run-time
    /// channel count `$nj` (one of the listed literals) and fullness.
    macro_rules! tap_tiles {
        ($s:ty, $nu:literal, $op:ident, $j0:ident, $nj:ident, $p0:ident, $full:ident, [$($n:literal),*]) => {
            match ($nj, $full) {
                $(
                    ($n, true) => tap_tile::<$s, $n, $nu, true>($op, $j0, $p0),
                    ($n, false) => tap_tile::<$s, $n, $nu, false>($op, $j0, $p0),
                )*
                _ => {}
            }
        };
    }

    /// [`Lanes::tap_tile_dyn`] of [`Avx512`] (`nj ≤ 8`).
    ///
    /// # Safety
    /// As [`tap_tile`], with AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn tap_tile_avx512(op: &TapConv<'_>, j0: usize, nj: usize, p0: usize, full: bool) {
        tap_tiles!(Avx512, 3, op, j0, nj, p0, full, [8, 7, 6, 5, 4, 3, 2, 1]);
    }

    /// [`Lanes::tap_tile_dyn`] of [`Avx2`] (`nj ≤ 6`).
    ///
    /// # Safety
    /// As [`tap_tile`], with AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tap_tile_avx2(op: &TapConv<'_>, j0: usize, nj: usize, p0: usize, full: bool) {
        tap_tiles!(Avx2, 2, op, j0, nj, p0, full, [6, 5, 4, 3, 2, 1]);
    }

    /// All tiles of one [`TapConv`], optionally only the position tiles
    /// `[t0, t1)` (to split a single sample across threads).
    ///
    /// # Safety
    /// As [`tap_tile`].
    unsafe fn tap_conv<S: Lanes>(op: &TapConv<'_>, tiles: std::ops::Range<usize>) {
        // Output-channel blocks outside, positions inside: one block's
        // weights (C_in·T·NO floats, 9 KB for 32 channels 3×3 at NO = 8)
        // stay in L1 while the input rows stream past, and consecutive
        // position tiles share most of their input rows. (Positions outside
        // made every tile re-read all C_in·T·C_out weights: more than L1
        // holds.)
        let span = S::N * S::NU;
        for (j0, nj) in channel_blocks::<S>(op.j_total) {
            for pt in tiles.clone() {
                let p0 = pt * span;
                S::tap_tile_dyn(op, j0, nj, p0, p0 + span <= op.positions);
            }
        }
    }

    /// The output-channel blocks of `S`'s forward tiles over `j_total`
    /// channels, as `(first channel, count)`: at most `S::NO` each and as
    /// even as possible (32 channels at NO = 6: 6, 6, 5, 5, 5, 5 rather than
    /// five of 6 and one of 2).
    fn channel_blocks<S: Lanes>(j_total: usize) -> impl Iterator<Item = (usize, usize)> {
        let blocks = j_total.div_ceil(S::NO);
        (0..blocks).scan(0, move |j0, blk| {
            let nj = j_total / blocks + usize::from(blk < j_total % blocks);
            let first = *j0;
            *j0 += nj;
            Some((first, nj))
        })
    }

    /// Weights `[entries][j_total]` re-laid block by block for
    /// [`TapConv::wt`]: block `(j0, nj)` of [`channel_blocks`] holds
    /// `[entries][nj]` contiguously from `entries · j0`. A tile then reads
    /// its block's `entries · nj` floats as one dense run (7 KB for 32
    /// input channels 3×3 at 6 channels) rather than `nj` floats from each
    /// of `entries` rows `j_total` apart, which touched a cache line or two
    /// per entry, mapped to half of L1's sets, and did not stay in L1 next
    /// to the input rows.
    fn pack_blocks<S: Lanes>(wt: &[f32], j_total: usize) -> Vec<f32> {
        if j_total == 0 {
            return Vec::new();
        }
        let n_entries = wt.len() / j_total;
        let mut packed = Vec::with_capacity(wt.len());
        for (j0, nj) in channel_blocks::<S>(j_total) {
            for k in 0..n_entries {
                packed.extend_from_slice(&wt[k * j_total + j0..k * j_total + j0 + nj]);
            }
        }
        packed
    }

    /// Position tiles of `S`'s forward covering `positions`.
    fn position_tiles<S: Lanes>(positions: usize) -> usize {
        positions.div_ceil(S::N * S::NU)
    }

    /// See [`super::pointwise`]; false (nothing written) below AVX2.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn pointwise(
        isa: CpuIsa,
        wt: &[f32],
        c_in: usize,
        c_out: usize,
        bias: &[f32],
        x: &[f32],
        n: usize,
        out: &mut [f32],
    ) -> bool {
        assert!(wt.len() == c_in * c_out && x.len() == c_in * n && out.len() == c_out * n);
        assert!(bias.is_empty() || bias.len() == c_out);
        match at(isa) {
            CpuIsa::Portable => return false,
            CpuIsa::Avx2 => pointwise_with::<Avx2>(wt, c_in, c_out, bias, x, n, out),
            _ => pointwise_with::<Avx512>(wt, c_in, c_out, bias, x, n, out),
        }
        true
    }

    /// [`pointwise`] with the kernels of `S` (whose features the CPU has;
    /// sizes checked by the caller).
    #[allow(clippy::too_many_arguments)]
    fn pointwise_with<S: Lanes>(
        wt: &[f32],
        c_in: usize,
        c_out: usize,
        bias: &[f32],
        x: &[f32],
        n: usize,
        out: &mut [f32],
    ) {
        let entries: Vec<usize> = (0..c_in).map(|c| c * n).collect();
        let packed = pack_blocks::<S>(wt, c_out);
        let op = TapConv {
            inp: x.as_ptr(),
            entries: &entries,
            wt: &packed,
            j_total: c_out,
            bias,
            relu: false,
            out: SendPtr(out.as_mut_ptr()),
            ostride: n,
            positions: n,
            compact: None,
        };
        // SAFETY: `pointwise` picked `S` from the CPU's level and asserted
        // the sizes, and the tiles read `x[c·n + p]` and write `out[o·n + p]`
        // only for p < n.
        unsafe { tap_conv::<S>(&op, 0..position_tiles::<S>(n)) }
    }

    /// `isa` lowered to what this CPU has, so that it can pick the kernels.
    fn at(isa: CpuIsa) -> CpuIsa {
        isa.min(isa::detected_cpu_isa())
    }

    /// Forward weights `w[o][c][t]` → `[c][t][o]`.
    fn transpose_forward(g: &ConvGeom, w: &[f32]) -> Vec<f32> {
        let t_n = g.k * g.k;
        let mut wt = vec![0.0f32; w.len()];
        for o in 0..g.c_out {
            for c in 0..g.c_in {
                for t in 0..t_n {
                    wt[(c * t_n + t) * g.c_out + o] = w[(o * g.c_in + c) * t_n + t];
                }
            }
        }
        wt
    }

    /// Input-gradient weights: `w[o][c][t]` → `[o][t'][c]` with the taps
    /// reversed (t' = T−1−t), to pair with offsets `PAD − tap(t)`.
    fn transpose_backward(g: &ConvGeom, w: &[f32]) -> Vec<f32> {
        let t_n = g.k * g.k;
        let mut wt = vec![0.0f32; w.len()];
        for o in 0..g.c_out {
            for c in 0..g.c_in {
                for t in 0..t_n {
                    wt[(o * t_n + (t_n - 1 - t)) * g.c_in + c] = w[(o * g.c_in + c) * t_n + t];
                }
            }
        }
        wt
    }

    /// `relu?(conv(x, w) + b)` for a whole batch (stride 1 or 2, no
    /// padding) at `isa` (lowered to what the CPU has); returns
    /// `[batch, c_out, oh, ow]`, or `None` below AVX2 (nothing run).
    pub(crate) fn forward<T: InputElem>(
        isa: CpuIsa,
        g: &ConvGeom,
        x: &[T],
        w: &[f32],
        b: &[f32],
        relu: bool,
    ) -> Option<Vec<f32>> {
        match at(isa) {
            CpuIsa::Portable => None,
            CpuIsa::Avx2 => Some(forward_with::<Avx2, T>(g, x, w, b, relu)),
            _ => Some(forward_with::<Avx512, T>(g, x, w, b, relu)),
        }
    }

    /// [`forward`] with the kernels of `S` (whose features the CPU has).
    fn forward_with<S: Lanes, T: InputElem>(
        g: &ConvGeom,
        x: &[T],
        w: &[f32],
        b: &[f32],
        relu: bool,
    ) -> Vec<f32> {
        let wide = Wide::new(g);
        let entries = wide.entries(g);
        let wt = pack_blocks::<S>(&transpose_forward(g, w), g.c_out);
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let n = g.batch * out_len;
        if n == 0 {
            return Vec::new();
        }
        // Every element of `y` is written exactly once below (by the tiles'
        // compact stores, or through `compact_rows`), so it is not
        // zero-filled first.
        let mut y: Vec<f32> = Vec::with_capacity(n);
        let yp = SendPtr(y.as_mut_ptr());
        let ntiles = position_tiles::<S>(wide.p);
        // rows of at least 16 positions: the tiles store the valid outputs
        // straight into `y`; narrower rows go through a wide scratch
        let direct_out = wide.row >= 16;
        let run = |x_b: &[f32], out: *mut f32, tiles: std::ops::Range<usize>| {
            let op = TapConv {
                inp: x_b.as_ptr(),
                entries: &entries,
                wt: &wt,
                j_total: g.c_out,
                bias: b,
                relu,
                out: SendPtr(out),
                ostride: if direct_out { g.oh * g.ow } else { wide.p },
                positions: wide.p,
                compact: direct_out.then_some(Compact {
                    row: wide.row,
                    ow: g.ow,
                }),
            };
            // SAFETY: `forward` picked `S` from the CPU's level; reads stay below
            // `entry + p ≤` the end of each (phase) channel (masked beyond
            // `wide.p`; `x_b` is phase-split for stride 2); writes stay in
            // the `c_out` rows of `out`: `[0, oh·ow)` of each (compact: wide
            // position oy·row + ox < wide.p with ox < ow maps below oh·ow)
            // or `[0, wide.p)` of each (the wide scratch).
            unsafe { tap_conv::<S>(&op, tiles) }
        };
        if g.batch == 1 && rayon::current_num_threads() > 1 {
            // acting: split the positions of the one sample across threads
            let mut scratch = vec![0.0f32; if direct_out { 0 } else { g.c_out * wide.p }];
            let out = SendPtr(if direct_out {
                yp.get()
            } else {
                scratch.as_mut_ptr()
            });
            let chunks = rayon::current_num_threads() * 2;
            let per = ntiles.div_ceil(chunks).max(1);
            let mut buf = Vec::new();
            let xs = sample_input(S::ISA, g, &wide, x, &mut buf);
            (0..ntiles.div_ceil(per)).into_par_iter().for_each(|i| {
                run(xs, out.get(), i * per..((i + 1) * per).min(ntiles));
            });
            // SAFETY: `y` has capacity `n = out_len`; the tiles (compact) or
            // `compact_rows` wrote all of it.
            unsafe {
                if !direct_out {
                    compact_rows(g, &wide, &scratch, yp.get());
                }
                y.set_len(n);
            }
            return y;
        }
        let per = super::super::samples_per_task(g.batch);
        (0..g.batch.div_ceil(per)).into_par_iter().for_each(|task| {
            let mut scratch = vec![0.0f32; if direct_out { 0 } else { g.c_out * wide.p }];
            let mut buf = Vec::new();
            for s in task * per..((task + 1) * per).min(g.batch) {
                let x_b =
                    sample_input(S::ISA, g, &wide, &x[s * in_len..(s + 1) * in_len], &mut buf);
                // SAFETY (of the offset): sample `s` owns
                // `[s·out_len, (s+1)·out_len)` of `y`'s capacity; no other
                // task writes there.
                let y_s = unsafe { yp.get().add(s * out_len) };
                if direct_out {
                    run(x_b, y_s, 0..ntiles);
                } else {
                    run(x_b, scratch.as_mut_ptr(), 0..ntiles);
                    // SAFETY: as above.
                    unsafe { compact_rows(g, &wide, &scratch, y_s) };
                }
            }
        });
        // SAFETY: every sample's range was written above.
        unsafe { y.set_len(n) };
        y
    }

    /// Copies the valid positions of the wide rows (`wide.p` per channel)
    /// into the compact `[c_out, oh, ow]` output of one sample at `y`.
    ///
    /// # Safety
    /// `y` must be valid for `c_out·oh·ow` writes (initialised or not).
    unsafe fn compact_rows(g: &ConvGeom, wide: &Wide, src: &[f32], y: *mut f32) {
        for o in 0..g.c_out {
            let src = &src[o * wide.p..];
            for oy in 0..g.oh {
                let from = &src[oy * wide.row..oy * wide.row + g.ow];
                let to = y.add((o * g.oh + oy) * g.ow);
                std::ptr::copy_nonoverlapping(from.as_ptr(), to, g.ow);
            }
        }
    }

    /// One input sample as the tiles read it: split into its phases for
    /// stride 2 (converted to f32 on the way), itself for an f32 stride-1
    /// input, converted to f32 otherwise. `buf` is the scratch the copies go
    /// to (grown on first use, reused for the following samples).
    fn sample_input<'a, T: InputElem>(
        isa: CpuIsa,
        g: &ConvGeom,
        wide: &Wide,
        x: &'a [T],
        buf: &'a mut Vec<f32>,
    ) -> &'a [f32] {
        if wide.phases == 1 {
            if let Some(x) = T::as_f32(x) {
                return x;
            }
        }
        buf.resize(wide.in_len(g), 0.0);
        if wide.phases == 4 {
            wide.split_phases(isa, g, x, buf);
        } else {
            buf.iter_mut().zip(x).for_each(|(d, &v)| *d = v.into());
        }
        buf
    }

    /// One sample `x` (`[C, H, W]`, f32 or u8) as the tap kernels read it:
    /// for stride 2 its parity phases `[C][4][⌈H/2⌉·⌈W/2⌉]` (phase
    /// `(y mod 2)·2 + x mod 2`, zero where H or W is odd), for stride 1 the
    /// sample itself as f32 `[C][H·W]`. Written into `buf` where a copy is
    /// needed (grown on first use, reused for the following samples). The
    /// phase split uses the vector permutes of `isa` (lowered to what the
    /// CPU has).
    pub(crate) fn staged_sample<'a, T: InputElem>(
        isa: CpuIsa,
        g: &ConvGeom,
        x: &'a [T],
        buf: &'a mut Vec<f32>,
    ) -> &'a [f32] {
        sample_input(isa, g, &Wide::new(g), x, buf)
    }

    /// Builds `G[o, PAD + p]` for one sample from its output gradient `dy`
    /// (compact `[c_out, oh, ow]`), masked by `y > 0` when `relu`; adds the
    /// bias gradient into `db` when given.
    fn build_grad(
        g: &ConvGeom,
        wide: &Wide,
        dy: &[f32],
        y: &[f32],
        relu: bool,
        gbuf: &mut [f32],
        mut db: Option<&mut [f32]>,
    ) {
        let gs = wide.gstride();
        let ohw = g.oh * g.ow;
        for o in 0..g.c_out {
            let dst = &mut gbuf[o * gs..(o + 1) * gs];
            dst[..wide.pad].fill(0.0);
            for oy in 0..g.oh {
                let row = &mut dst[wide.pad + oy * wide.row..wide.pad + (oy + 1) * wide.row];
                let src = &dy[o * ohw + oy * g.ow..o * ohw + (oy + 1) * g.ow];
                if relu {
                    let ys = &y[o * ohw + oy * g.ow..o * ohw + (oy + 1) * g.ow];
                    for ((d, &s), &v) in row.iter_mut().zip(src).zip(ys) {
                        *d = if v > 0.0 { s } else { 0.0 };
                    }
                } else {
                    row[..g.ow].copy_from_slice(src);
                }
                row[g.ow..].fill(0.0);
            }
            dst[wide.pad + g.oh * wide.row..].fill(0.0);
            if let Some(db) = db.as_deref_mut() {
                // one sum over the channel: its thrown-away columns are zeros
                db[o] += super::super::conv_cpu::sum_f32(&dst[wide.pad..]);
            }
        }
    }

    /// The operands of the weight-gradient tiles of one sample.
    pub(super) struct DwConv<'a> {
        /// `G[o, PAD + p]`, channels `gstride` apart.
        gbuf: &'a [f32],
        gstride: usize,
        pad: usize,
        /// The (phase-split) input sample; entry m reads `x[entries[m] + p]`.
        x: &'a [f32],
        entries: &'a [usize],
        positions: usize,
        /// `dw[o][c·T + t]` partial sums, `m_total = c_in·T` per row.
        m_total: usize,
    }

    /// `dw[o][m] += Σ_p G[o, PAD + p] · x[c(m), p + tap(m)]` for
    /// `o ∈ [o0, o0 + NJ)`, `m ∈ [m0, m0 + NM)`.
    ///
    /// # Safety
    /// The CPU features of `S`; the buffers must cover the geometry.
    #[inline(always)]
    unsafe fn dw_tile<S: Lanes, const NJ: usize, const NM: usize>(
        op: &DwConv<'_>,
        dw: &mut [f32],
        o0: usize,
        m0: usize,
    ) {
        let gp: [*const f32; NJ] =
            std::array::from_fn(|j| op.gbuf.as_ptr().add((o0 + j) * op.gstride + op.pad));
        let xp: [*const f32; NM] = std::array::from_fn(|i| op.x.as_ptr().add(op.entries[m0 + i]));
        let mut acc = [[S::zero(); NM]; NJ];
        let full = op.positions - op.positions % S::N;
        let mut p = 0;
        // One vector of positions at `p`, loaded with `$load`. Written out
        // in place (not a helper taking `&mut acc`, which kept the
        // accumulators in memory: a store per FMA).
        macro_rules! step {
            ($load:expr) => {{
                let mut gv = [S::zero(); NJ];
                for j in 0..NJ {
                    gv[j] = $load(gp[j].add(p));
                }
                for i in 0..NM {
                    let xv = $load(xp[i].add(p));
                    for j in 0..NJ {
                        acc[j][i] = S::fmadd(gv[j], xv, acc[j][i]);
                    }
                }
            }};
        }
        if S::DW_MASK_EVERY_STEP {
            while p < op.positions {
                let m = S::prefix(op.positions - p);
                step!(|q: *const f32| S::load_masked(q, m));
                p += S::N;
            }
        } else {
            while p < full {
                step!(|q: *const f32| S::load(q));
                p += S::N;
            }
            if p < op.positions {
                let m = S::prefix(op.positions - p);
                step!(|q: *const f32| S::load_masked(q, m));
            }
        }
        for j in 0..NJ {
            for i in 0..NM {
                dw[(o0 + j) * op.m_total + m0 + i] += S::sum(acc[j][i]);
            }
        }
    }

    /// [`dw_tile`] of `$s` for a run-time tile size (`$nj`, `$nm`), each one
    /// of the listed literals.
    macro_rules! dw_tiles {
        ($s:ty, $op:ident, $dw:ident, $o0:ident, $nj:ident, $m0:ident, $nm:ident,
         [$($j:literal),*], $nms:tt) => {
            match $nj {
                $( $j => dw_tiles!(@nm $s, $j, $op, $dw, $o0, $m0, $nm, $nms), )*
                _ => {}
            }
        };
        (@nm $s:ty, $j:literal, $op:ident, $dw:ident, $o0:ident, $m0:ident, $nm:ident,
         [$($m:literal),*]) => {
            match $nm {
                $( $m => dw_tile::<$s, $j, $m>($op, $dw, $o0, $m0), )*
                _ => {}
            }
        };
    }

    /// [`Lanes::dw_tile_dyn`] of [`Avx512`] (`nj ≤ 4`, `nm ≤ 6`).
    ///
    /// # Safety
    /// As [`dw_tile`], with AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn dw_tile_avx512(
        op: &DwConv<'_>,
        dw: &mut [f32],
        o0: usize,
        nj: usize,
        m0: usize,
        nm: usize,
    ) {
        dw_tiles!(
            Avx512,
            op,
            dw,
            o0,
            nj,
            m0,
            nm,
            [4, 3, 2, 1],
            [6, 5, 4, 3, 2, 1]
        );
    }

    /// [`Lanes::dw_tile_dyn`] of [`Avx2`] (`nj ≤ 3`, `nm ≤ 4`).
    ///
    /// # Safety
    /// As [`dw_tile`], with AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn dw_tile_avx2(
        op: &DwConv<'_>,
        dw: &mut [f32],
        o0: usize,
        nj: usize,
        m0: usize,
        nm: usize,
    ) {
        dw_tiles!(Avx2, op, dw, o0, nj, m0, nm, [3, 2, 1], [4, 3, 2, 1]);
    }

    /// Gradients of `relu?(conv(x, w) + b)` (no padding; stride 1, or
    /// stride 2 without the input gradient) given its output `y` and output
    /// gradient `dy`, at `isa` (lowered to what the CPU has); `None` below
    /// AVX2 (nothing run).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward<T: InputElem>(
        isa: CpuIsa,
        g: &ConvGeom,
        x: &[T],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        relu: bool,
        need: GradMask,
    ) -> Option<ConvGrads> {
        match at(isa) {
            CpuIsa::Portable => None,
            CpuIsa::Avx2 => Some(backward_with::<Avx2, T>(g, x, w, y, dy, relu, need)),
            _ => Some(backward_with::<Avx512, T>(g, x, w, y, dy, relu, need)),
        }
    }

    /// [`backward`] with the kernels of `S` (whose features the CPU has).
    #[allow(clippy::too_many_arguments)]
    fn backward_with<S: Lanes, T: InputElem>(
        g: &ConvGeom,
        x: &[T],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        relu: bool,
        need: GradMask,
    ) -> ConvGrads {
        let wide = Wide::new(g);
        let entries = wide.entries(g);
        // input-gradient entries (stride 1 only: `conv_cpu::backward` never
        // asks the direct kernels for a stride-2 input gradient):
        // channel o of G at PAD − tap, paired with the reversed weights
        let gs = wide.gstride();
        let dx_entries: Vec<usize> = if need.dx {
            let taps = &entries[..wide.taps];
            (0..g.c_out)
                .flat_map(|o| taps.iter().rev().map(move |&t| o * gs + wide.pad - t))
                .collect()
        } else {
            Vec::new()
        };
        let wdt = if need.dx {
            pack_blocks::<S>(&transpose_backward(g, w), g.c_in)
        } else {
            Vec::new()
        };
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let m_total = g.c_in * wide.taps;
        let dw_len = if need.dw { g.c_out * m_total } else { 0 };
        let db_len = if need.db { g.c_out } else { 0 };
        let per = super::super::samples_per_task(g.batch);
        let dx_tiles = position_tiles::<S>(wide.hw);

        // Every element of dx is written once by the input-gradient tiles
        // (all H·W positions of every channel), so it is not zero-filled.
        let mut dx: Option<Vec<f32>> = need.dx.then(|| Vec::with_capacity(g.batch * in_len));
        let dxp = dx.as_mut().map(|d| SendPtr(d.as_mut_ptr()));
        let work = |first: usize| -> (Vec<f32>, Vec<f32>) {
            let n = per.min(g.batch - first);
            let mut dw = vec![0.0f32; dw_len];
            let mut db = vec![0.0f32; db_len];
            let mut gbuf = vec![0.0f32; g.c_out * gs];
            let mut buf = Vec::new();
            for s in first..first + n {
                let dy_b = &dy[s * out_len..(s + 1) * out_len];
                let y_b = &y[s * out_len..(s + 1) * out_len];
                build_grad(
                    g,
                    &wide,
                    dy_b,
                    y_b,
                    relu,
                    &mut gbuf,
                    need.db.then_some(db.as_mut_slice()),
                );
                if need.dw {
                    let x_b =
                        sample_input(S::ISA, g, &wide, &x[s * in_len..(s + 1) * in_len], &mut buf);
                    let op = DwConv {
                        gbuf: &gbuf,
                        gstride: gs,
                        pad: wide.pad,
                        x: x_b,
                        entries: &entries,
                        positions: wide.p,
                        m_total,
                    };
                    let mut o0 = 0;
                    while o0 < g.c_out {
                        let nj = S::DW_NO.min(g.c_out - o0);
                        let mut m0 = 0;
                        while m0 < m_total {
                            let nm = S::DW_NM.min(m_total - m0);
                            // SAFETY: `backward` picked `S` from the CPU's level; reads of
                            // G stay in `[PAD, PAD + P)` of each channel and
                            // reads of x below `entry + P ≤` the end of each
                            // (phase) channel (masked beyond).
                            unsafe { S::dw_tile_dyn(&op, &mut dw, o0, nj, m0, nm) };
                            m0 += nm;
                        }
                        o0 += nj;
                    }
                }
                if let Some(dxp) = dxp {
                    let op = TapConv {
                        inp: gbuf.as_ptr(),
                        entries: &dx_entries,
                        wt: &wdt,
                        j_total: g.c_in,
                        bias: &[],
                        relu: false,
                        // SAFETY (of the offset): sample `s` owns
                        // `[s·in_len, (s+1)·in_len)` of dx's capacity.
                        out: SendPtr(unsafe { dxp.get().add(s * in_len) }),
                        ostride: wide.hw,
                        positions: wide.hw,
                        compact: None,
                    };
                    // SAFETY: `S` as above; reads at `q + PAD − tap` lie in
                    // `[0, PAD + H·W)` of each G channel; writes in `[0, H·W)`
                    // of each of the `c_in` rows of this sample's dx.
                    unsafe { tap_conv::<S>(&op, 0..dx_tiles) };
                }
            }
            (dw, db)
        };

        let partials: Vec<(Vec<f32>, Vec<f32>)> = (0..g.batch.div_ceil(per))
            .into_par_iter()
            .map(|i| work(i * per))
            .collect();
        if let Some(dx) = dx.as_mut() {
            // SAFETY: every sample's dx range was written by `work`.
            unsafe { dx.set_len(g.batch * in_len) };
        }
        let (dw, db) = super::super::conv_cpu::sum_partials(&partials, need, dw_len, db_len);
        ConvGrads { dx, dw, db }
    }
}

/// The kernels of every vector level called side by side through their
/// `isa` parameter (no process-wide state): AVX2, AVX-512 and the im2col
/// path (`Portable`) agree, and the vector phase splits equal the scalar
/// one exactly. A level the CPU lacks runs as the one it has, which the
/// tests check too.
#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::super::conv_cpu::{self, GradMask};
    use super::super::im2col::ConvGeom;
    use super::super::isa::{detected_cpu_isa, CpuIsa};
    use super::*;

    use crate::test_util::{max_rel_err as rel, uniform_vec as random};

    const VECTOR: [CpuIsa; 2] = [CpuIsa::Avx2, CpuIsa::Avx512];

    #[test]
    fn levels_agree_with_each_other_and_the_im2col_path() {
        let mut rng = ChaCha8Rng::seed_from_u64(1818);
        for i in 0..24 {
            let stride = 1 + (i % 2);
            let k = [2usize, 3, 3, 5][rng.gen_range(0..4)];
            let h = rng.gen_range(k..=26);
            let w = h + rng.gen_range(0..=20usize);
            let batch = [1usize, 2, 3][rng.gen_range(0..3)];
            let (c_in, c_out) = (rng.gen_range(1..=11), rng.gen_range(1..=13));
            let g = ConvGeom::new(batch, c_in, h, w, c_out, k, stride, 0).unwrap();
            let x = random(&mut rng, batch * g.in_len());
            let wt = random(&mut rng, c_out * c_in * k * k);
            let b = random(&mut rng, c_out);
            let relu = rng.gen_bool(0.5);
            let y_ref = conv_cpu::forward(CpuIsa::Portable, &g, &x, &wt, &b, relu);
            let dy = random(&mut rng, batch * g.out_len());
            let need = GradMask {
                dx: stride == 1,
                dw: true,
                db: true,
            };
            let r = conv_cpu::backward(CpuIsa::Portable, &g, &x, &wt, &y_ref, &dy, relu, need);
            assert!(forward(CpuIsa::Portable, &g, &x, &wt, &b, relu).is_none());
            for isa in VECTOR {
                assert!(supports(&g, isa) == (detected_cpu_isa() >= CpuIsa::Avx2));
                let Some(y) = forward(isa, &g, &x, &wt, &b, relu) else {
                    // no AVX2 on this CPU: nothing runs, the caller falls back
                    assert!(detected_cpu_isa() < CpuIsa::Avx2);
                    continue;
                };
                let e = rel(&y, &y_ref);
                assert!(e <= 1e-5, "{isa} {i}: forward rel err {e}");
                let d = backward(isa, &g, &x, &wt, &y_ref, &dy, relu, need).unwrap();
                for (name, a, b) in [
                    ("dx", &d.dx, &r.dx),
                    ("dw", &d.dw, &r.dw),
                    ("db", &d.db, &r.db),
                ] {
                    match (a, b) {
                        (Some(a), Some(b)) => {
                            let e = rel(a, b);
                            assert!(e <= 1e-5, "{isa} {i}: {name} rel err {e}");
                        }
                        (None, None) => {}
                        _ => panic!("{isa} {i}: {name} presence differs"),
                    }
                }
            }
        }
    }

    #[test]
    fn phase_splits_of_every_level_equal_the_scalar_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in [1usize, 2, 15, 16, 17, 31, 32, 33, 47, 84, 85] {
            let f: Vec<f32> = random(&mut rng, n);
            let u: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
            let m = n.div_ceil(2);
            let split = |isa: CpuIsa, f32_in: bool| {
                let (mut e, mut o) = (vec![f32::NAN; m], vec![f32::NAN; m]);
                if f32_in {
                    imp_deinterleave(isa, &f, &mut e, &mut o);
                } else {
                    imp_deinterleave(isa, &u, &mut e, &mut o);
                }
                (e, o)
            };
            for f32_in in [true, false] {
                let want = split(CpuIsa::Portable, f32_in);
                for isa in VECTOR {
                    assert_eq!(split(isa, f32_in), want, "{isa} n = {n} f32 = {f32_in}");
                }
                // the scalar split itself
                let src: Vec<f32> = if f32_in {
                    f.clone()
                } else {
                    u.iter().map(|&v| v as f32).collect()
                };
                for j in 0..m {
                    assert_eq!(want.0[j], src[2 * j]);
                    assert_eq!(want.1[j], src.get(2 * j + 1).copied().unwrap_or(0.0));
                }
            }
        }
    }

    #[test]
    fn pointwise_of_every_level_matches_the_sgemm() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for (c_in, c_out, n) in [
            (1usize, 1usize, 1usize),
            (10, 10, 99),
            (32, 32, 1225),
            (3, 7, 50),
        ] {
            let wt = random(&mut rng, c_in * c_out);
            let x = random(&mut rng, c_in * n);
            let b = random(&mut rng, c_out);
            let mut want = vec![0.0; c_out * n];
            pointwise(CpuIsa::Portable, &wt, c_in, c_out, &b, &x, n, &mut want);
            for isa in VECTOR {
                let mut got = vec![f32::NAN; c_out * n];
                pointwise(isa, &wt, c_in, c_out, &b, &x, n, &mut got);
                let e = rel(&got, &want);
                assert!(e <= 1e-5, "{isa} ({c_in}, {c_out}, {n}): rel err {e}");
            }
        }
    }
}
