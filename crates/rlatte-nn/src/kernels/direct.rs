//! Direct ("implicit GEMM") AVX-512 convolution for unpadded convolutions of
//! stride 1 and 2: every K×K layer (K > 1) of our encoders. Stride 2 (the
//! first layers) runs as stride 1 on the input split into its four
//! (row, column) parity phases; its backward gives the weight and bias
//! gradients only (the first layer needs no input gradient; when one is
//! asked for, `conv_cpu` adds it from the im2col path).
//!
//! No im2col and no col2im. The trick: index each output position by its
//! *input*-row-major address `p = oy·W + ox` ("wide" positions). Then the tap
//! `(ky, kx)` of every output reads the input at `p + ky·W + kx`, a constant
//! offset, so a run of 16 consecutive wide positions is one unaligned vector
//! load from the input channel. Wide positions with `ox ≥ OW` are computed
//! and thrown away (2/W of the work). Only wide positions
//! `p < P = (OH−1)·W + OW` are computed, which keeps every read inside its
//! channel.
//!
//! Three kernels share that trick:
//! - **forward** (and the input gradient, which is the same kernel on the
//!   front-padded output gradient with negated taps): tiles of 8 output
//!   channels × 48 positions held in 24 `zmm` accumulators; per (input channel,
//!   tap) 3 vector loads of the input and 8 broadcasts of the weights feed 24
//!   FMAs.
//! - **weight gradient**: tiles of 4 output channels × 6 (input channel, tap)
//!   pairs; per 16 positions 4 + 6 vector loads feed 24 FMAs; one horizontal
//!   sum per accumulator and sample.
//!
//! The input gradient and the weight gradient read the output gradient from
//! one per-sample buffer `G[o, PAD + p]` (ReLU mask applied, zeros at the
//! thrown-away positions and in a front pad of `PAD = (K−1)·W + (K−1)`), built
//! in one pass that also sums the bias gradient.
//!
//! [`supports`] sends 1×1 convolutions to the sgemm path, which is faster
//! for them.
//!
//! Everything here needs AVX-512F at run time ([`available`]); callers fall
//! back to the im2col path otherwise.

#[cfg(target_arch = "x86_64")]
pub(crate) use imp::{backward, forward, staged_sample};

/// A 1×1 convolution of one sample on one thread:
/// `out[o·n + p] = bias[o] + Σ_c wt[c·c_out + o] · x[c·n + p]` (`bias` empty:
/// none), for `x: [c_in, n]`, `wt: [c_in, c_out]` (the weight transposed),
/// `out: [c_out, n]`. The forward tile of the direct kernels with one tap
/// (no packing, unlike a GEMM call on such small matrices) when the CPU has
/// AVX-512F; an sgemm otherwise.
pub(crate) fn pointwise(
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
    if available() {
        // SAFETY: AVX-512F checked; the sizes were asserted above, and the
        // tiles read `x[c·n + p]` and write `out[o·n + p]` only for p < n
        unsafe { imp::pointwise(wt, c_in, c_out, bias, x, n, out) };
        return;
    }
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

use std::sync::atomic::{AtomicBool, Ordering};

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Switch the direct kernels on or off for the whole process (on by
/// default). Off, stride-1 convolutions take the im2col + sgemm path too: for
/// A/B comparisons of speed and results.
pub fn set_direct_kernels_enabled(enabled: bool) {
    ENABLED.store(enabled, Ordering::Relaxed);
}

/// Whether the direct kernels are switched on (see
/// [`set_direct_kernels_enabled`]) and this CPU can run them.
pub fn direct_kernels_active() -> bool {
    ENABLED.load(Ordering::Relaxed) && available()
}

/// Whether the direct forward runs for `g`: a K×K kernel with K > 1, stride
/// 1 or 2, no padding, switched on, and AVX-512F. A 1×1 convolution is
/// already a plain GEMM on the NCHW sample, which the sgemm path runs faster
/// (measured side by side in `benches/benches/kernels.rs`).
pub(crate) fn supports(g: &super::im2col::ConvGeom) -> bool {
    g.k > 1 && (g.stride == 1 || g.stride == 2) && g.pad == 0 && direct_kernels_active()
}

/// Whether this CPU has AVX-512F (checked once).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static HAS: OnceLock<bool> = OnceLock::new();
        *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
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
    use super::super::{InputElem, SendPtr};

    /// Positions per forward tile (3 vectors of 16).
    const NU: usize = 3;
    /// Output channels per forward tile.
    const NO: usize = 8;
    /// Output channels per weight-gradient tile.
    const DW_NO: usize = 4;
    /// (input channel, tap) pairs per weight-gradient tile.
    const DW_NM: usize = 6;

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
        fn split_phases<T: InputElem>(&self, g: &ConvGeom, x: &[T], out: &mut [f32]) {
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
                        deinterleave(srow, e, o);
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
    /// for `j < e.len() = o.len() = ⌈src.len() / 2⌉`: AVX-512 permutes (f32,
    /// and u8 converted on the way) where the CPU has them.
    fn deinterleave<T: InputElem>(src: &[T], e: &mut [f32], o: &mut [f32]) {
        assert!(e.len() == src.len().div_ceil(2) && o.len() == e.len());
        if let Some(s) = T::as_f32(src) {
            // SAFETY: AVX-512F is checked by `supports` before any direct
            // kernel runs; the lengths are asserted above.
            return unsafe { deinterleave_f32(s, e, o) };
        }
        if let Some(s) = T::as_u8(src) {
            if super::super::avx512bw_available() {
                // SAFETY: AVX-512F (as above) and BW (checked here).
                return unsafe { deinterleave_u8(s, e, o) };
            }
        }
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

    /// [`deinterleave`] of f32.
    ///
    /// # Safety
    /// AVX-512F; `e` and `o` of `⌈src.len() / 2⌉`.
    #[target_feature(enable = "avx512f")]
    unsafe fn deinterleave_f32(src: &[f32], e: &mut [f32], o: &mut [f32]) {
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
    }

    /// [`deinterleave`] of u8, converted to f32.
    ///
    /// # Safety
    /// AVX-512F and BW; `e` and `o` of `⌈src.len() / 2⌉`.
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn deinterleave_u8(src: &[u8], e: &mut [f32], o: &mut [f32]) {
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
    }

    /// A lane mask for the 16 positions starting at `p` of `n`.
    #[inline(always)]
    fn lane_mask(p: usize, n: usize) -> u16 {
        if p + 16 <= n {
            0xffff
        } else if p >= n {
            0
        } else {
            (1u16 << (n - p)) - 1
        }
    }

    /// The operands of one run of [`tap_tile`] over all positions.
    struct TapConv<'a> {
        /// The input; entry k reads `inp[entries[k] + p]`.
        inp: *const f32,
        entries: &'a [usize],
        /// Weights `[entries][j_total]`.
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

    /// The mask of lanes `[a, b)` (`a ≤ b ≤ 16`).
    #[inline(always)]
    fn lanes(a: usize, b: usize) -> u16 {
        (((1u32 << b) - (1u32 << a)) & 0xffff) as u16
    }

    /// Where the 16 wide positions from `ps` go in the compact output: lanes
    /// of row `ps / row` at offset `off1` (mask `m1`), lanes of the next
    /// row at offset `off2` (mask `m2`, lane l written at `off2 + l`).
    #[inline(always)]
    fn compact_split(c: Compact, ps: usize, valid: u16) -> (usize, u16, isize, u16) {
        let (r0, x0) = (ps / c.row, ps % c.row);
        let m1 = if x0 < c.ow {
            lanes(0, (c.ow - x0).min(16))
        } else {
            0
        };
        let d = c.row - x0;
        let m2 = if d < 16 {
            lanes(d, (d + c.ow).min(16))
        } else {
            0
        };
        let off2 = ((r0 + 1) * c.ow) as isize - d as isize;
        (r0 * c.ow + x0, m1 & valid, off2, m2 & valid)
    }

    /// `out[j, p] = relu?(bias[j] + Σ_k wt[k][j] · inp[entries[k] + p])`
    /// for `j ∈ [j0, j0 + NJ)`, `p ∈ [p0, p0 + 48)` (masked at `positions`).
    ///
    /// # Safety
    /// AVX-512F must be available; every unmasked read and write must be in
    /// bounds of the buffers `op` points to.
    #[target_feature(enable = "avx512f")]
    unsafe fn tap_tile<const NJ: usize>(op: &TapConv<'_>, j0: usize, p0: usize) {
        let masks: [u16; NU] = std::array::from_fn(|u| lane_mask(p0 + 16 * u, op.positions));
        let mut acc = [[_mm512_setzero_ps(); NU]; NJ];
        if !op.bias.is_empty() {
            for (j, row) in acc.iter_mut().enumerate() {
                let b = _mm512_set1_ps(op.bias[j0 + j]);
                *row = [b; NU];
            }
        }
        let x0 = op.inp.add(p0);
        let mut wp = op.wt.as_ptr().add(j0);
        for &e in op.entries {
            let xs = x0.add(e);
            let mut xv = [_mm512_setzero_ps(); NU];
            for u in 0..NU {
                xv[u] = _mm512_maskz_loadu_ps(masks[u], xs.add(16 * u));
            }
            for (j, row) in acc.iter_mut().enumerate() {
                let wb = _mm512_set1_ps(*wp.add(j));
                for u in 0..NU {
                    row[u] = _mm512_fmadd_ps(xv[u], wb, row[u]);
                }
            }
            wp = wp.add(op.j_total);
        }
        let zero = _mm512_setzero_ps();
        let split: [(usize, u16, isize, u16); NU] = std::array::from_fn(|u| match op.compact {
            Some(c) => compact_split(c, p0 + 16 * u, masks[u]),
            None => (p0 + 16 * u, masks[u], 0, 0),
        });
        for (j, row) in acc.iter().enumerate() {
            let o = op.out.0.add((j0 + j) * op.ostride);
            for u in 0..NU {
                let v = if op.relu {
                    _mm512_max_ps(row[u], zero)
                } else {
                    row[u]
                };
                let (off1, m1, off2, m2) = split[u];
                _mm512_mask_storeu_ps(o.add(off1), m1, v);
                if m2 != 0 {
                    // lane l lands at off2 + l ≥ 0 (l ≥ the row break):
                    // the base itself may lie before the row, so it is
                    // formed with wrapping arithmetic and never read
                    _mm512_mask_storeu_ps(o.wrapping_offset(off2), m2, v);
                }
            }
        }
    }

    /// Runs [`tap_tile`] for output channels `[j0, j0 + nj)`, `nj ≤ 8`.
    ///
    /// # Safety
    /// As [`tap_tile`].
    #[target_feature(enable = "avx512f")]
    unsafe fn tap_tile_dyn(op: &TapConv<'_>, j0: usize, nj: usize, p0: usize) {
        match nj {
            8 => tap_tile::<8>(op, j0, p0),
            7 => tap_tile::<7>(op, j0, p0),
            6 => tap_tile::<6>(op, j0, p0),
            5 => tap_tile::<5>(op, j0, p0),
            4 => tap_tile::<4>(op, j0, p0),
            3 => tap_tile::<3>(op, j0, p0),
            2 => tap_tile::<2>(op, j0, p0),
            1 => tap_tile::<1>(op, j0, p0),
            _ => {}
        }
    }

    /// All tiles of one [`TapConv`], optionally only the position tiles
    /// `[t0, t1)` (to split a single sample across threads).
    ///
    /// # Safety
    /// As [`tap_tile`].
    unsafe fn tap_conv(op: &TapConv<'_>, tiles: std::ops::Range<usize>) {
        // Output-channel blocks outside, positions inside: one block's
        // weights (C_in·T·8 floats, 9 KB for 32 channels 3×3) stay in L1
        // while the input rows stream past, and consecutive position tiles
        // share most of their input rows. (Positions outside made every
        // tile re-read all C_in·T·C_out weights: more than L1 holds.)
        let mut j0 = 0;
        while j0 < op.j_total {
            let nj = NO.min(op.j_total - j0);
            for pt in tiles.clone() {
                tap_tile_dyn(op, j0, nj, pt * 16 * NU);
            }
            j0 += nj;
        }
    }

    /// See [`super::pointwise`].
    ///
    /// # Safety
    /// AVX-512F available; `wt`, `x`, `out` of `c_in·c_out`, `c_in·n` and
    /// `c_out·n` elements, `bias` empty or `c_out`.
    pub(crate) unsafe fn pointwise(
        wt: &[f32],
        c_in: usize,
        c_out: usize,
        bias: &[f32],
        x: &[f32],
        n: usize,
        out: &mut [f32],
    ) {
        let entries: Vec<usize> = (0..c_in).map(|c| c * n).collect();
        let op = TapConv {
            inp: x.as_ptr(),
            entries: &entries,
            wt,
            j_total: c_out,
            bias,
            relu: false,
            out: SendPtr(out.as_mut_ptr()),
            ostride: n,
            positions: n,
            compact: None,
        };
        tap_conv(&op, 0..position_tiles(n));
    }

    fn position_tiles(positions: usize) -> usize {
        positions.div_ceil(16 * NU)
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
    /// padding); returns `[batch, c_out, oh, ow]`.
    pub(crate) fn forward<T: InputElem>(
        g: &ConvGeom,
        x: &[T],
        w: &[f32],
        b: &[f32],
        relu: bool,
    ) -> Vec<f32> {
        let wide = Wide::new(g);
        let entries = wide.entries(g);
        let wt = transpose_forward(g, w);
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
        let ntiles = position_tiles(wide.p);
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
            // SAFETY: AVX-512F was checked by `supports`; reads stay below
            // `entry + p ≤` the end of each (phase) channel (masked beyond
            // `wide.p`; `x_b` is phase-split for stride 2); writes stay in
            // the `c_out` rows of `out`: `[0, oh·ow)` of each (compact: wide
            // position oy·row + ox < wide.p with ox < ow maps below oh·ow)
            // or `[0, wide.p)` of each (the wide scratch).
            unsafe { tap_conv(&op, tiles) }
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
            let xs = sample_input(g, &wide, x, &mut buf);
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
                let x_b = sample_input(g, &wide, &x[s * in_len..(s + 1) * in_len], &mut buf);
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
            wide.split_phases(g, x, buf);
        } else {
            buf.iter_mut().zip(x).for_each(|(d, &v)| *d = v.into());
        }
        buf
    }

    /// One sample `x` (`[C, H, W]`, f32 or u8) as the tap kernels read it:
    /// for stride 2 its parity phases `[C][4][⌈H/2⌉·⌈W/2⌉]` (phase
    /// `(y mod 2)·2 + x mod 2`, zero where H or W is odd), for stride 1 the
    /// sample itself as f32 `[C][H·W]`. Written into `buf` where a copy is
    /// needed (grown on first use, reused for the following samples).
    pub(crate) fn staged_sample<'a, T: InputElem>(
        g: &ConvGeom,
        x: &'a [T],
        buf: &'a mut Vec<f32>,
    ) -> &'a [f32] {
        sample_input(g, &Wide::new(g), x, buf)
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
    struct DwConv<'a> {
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
    /// AVX-512F must be available; the buffers must cover the geometry.
    #[target_feature(enable = "avx512f")]
    unsafe fn dw_tile<const NJ: usize, const NM: usize>(
        op: &DwConv<'_>,
        dw: &mut [f32],
        o0: usize,
        m0: usize,
    ) {
        let gp: [*const f32; NJ] =
            std::array::from_fn(|j| op.gbuf.as_ptr().add((o0 + j) * op.gstride + op.pad));
        let xp: [*const f32; NM] = std::array::from_fn(|i| op.x.as_ptr().add(op.entries[m0 + i]));
        let mut acc = [[_mm512_setzero_ps(); NM]; NJ];
        let mut p = 0;
        while p < op.positions {
            let mask = lane_mask(p, op.positions);
            let mut gv = [_mm512_setzero_ps(); NJ];
            for j in 0..NJ {
                gv[j] = _mm512_maskz_loadu_ps(mask, gp[j].add(p));
            }
            for i in 0..NM {
                let xv = _mm512_maskz_loadu_ps(mask, xp[i].add(p));
                for j in 0..NJ {
                    acc[j][i] = _mm512_fmadd_ps(gv[j], xv, acc[j][i]);
                }
            }
            p += 16;
        }
        for j in 0..NJ {
            for i in 0..NM {
                dw[(o0 + j) * op.m_total + m0 + i] += _mm512_reduce_add_ps(acc[j][i]);
            }
        }
    }

    /// Dispatches [`dw_tile`] on the runtime tile size.
    ///
    /// # Safety
    /// As [`dw_tile`].
    #[target_feature(enable = "avx512f")]
    unsafe fn dw_tile_dyn(
        op: &DwConv<'_>,
        dw: &mut [f32],
        o0: usize,
        nj: usize,
        m0: usize,
        nm: usize,
    ) {
        macro_rules! by_nm {
            ($nj:literal) => {
                match nm {
                    6 => dw_tile::<$nj, 6>(op, dw, o0, m0),
                    5 => dw_tile::<$nj, 5>(op, dw, o0, m0),
                    4 => dw_tile::<$nj, 4>(op, dw, o0, m0),
                    3 => dw_tile::<$nj, 3>(op, dw, o0, m0),
                    2 => dw_tile::<$nj, 2>(op, dw, o0, m0),
                    1 => dw_tile::<$nj, 1>(op, dw, o0, m0),
                    _ => {}
                }
            };
        }
        match nj {
            4 => by_nm!(4),
            3 => by_nm!(3),
            2 => by_nm!(2),
            1 => by_nm!(1),
            _ => {}
        }
    }

    /// Gradients of `relu?(conv(x, w) + b)` (no padding; stride 1, or
    /// stride 2 without the input gradient) given its output `y` and output
    /// gradient `dy`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward<T: InputElem>(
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
            transpose_backward(g, w)
        } else {
            Vec::new()
        };
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let m_total = g.c_in * wide.taps;
        let dw_len = if need.dw { g.c_out * m_total } else { 0 };
        let db_len = if need.db { g.c_out } else { 0 };
        let per = super::super::samples_per_task(g.batch);
        let dx_tiles = position_tiles(wide.hw);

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
                    let x_b = sample_input(g, &wide, &x[s * in_len..(s + 1) * in_len], &mut buf);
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
                        let nj = DW_NO.min(g.c_out - o0);
                        let mut m0 = 0;
                        while m0 < m_total {
                            let nm = DW_NM.min(m_total - m0);
                            // SAFETY: AVX-512F checked by `supports`; reads of
                            // G stay in `[PAD, PAD + P)` of each channel and
                            // reads of x below `entry + P ≤` the end of each
                            // (phase) channel (masked beyond).
                            unsafe { dw_tile_dyn(&op, &mut dw, o0, nj, m0, nm) };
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
                    // SAFETY: AVX-512F checked; reads at `q + PAD − tap` lie in
                    // `[0, PAD + H·W)` of each G channel; writes in `[0, H·W)`
                    // of each of the `c_in` rows of this sample's dx.
                    unsafe { tap_conv(&op, 0..dx_tiles) };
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
