//! Direct ("implicit GEMM") AVX-512 convolution for stride-1, unpadded
//! convolutions: every 3×3 and 1×1 layer after the first in our encoders.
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
pub(crate) use imp::{backward, forward};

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

/// Whether the direct kernels run for `g`: a K×K kernel with K > 1, stride
/// 1, no padding, switched on, and AVX-512F. A 1×1 convolution is already a
/// plain GEMM on the NCHW sample, which the sgemm path runs faster (measured
/// side by side in `benches/benches/kernels.rs`).
pub(crate) fn supports(g: &super::im2col::ConvGeom) -> bool {
    g.k > 1 && g.stride == 1 && g.pad == 0 && direct_kernels_active()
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

    /// Positions per forward tile (3 vectors of 16).
    const NU: usize = 3;
    /// Output channels per forward tile.
    const NO: usize = 8;
    /// Output channels per weight-gradient tile.
    const DW_NO: usize = 4;
    /// (input channel, tap) pairs per weight-gradient tile.
    const DW_NM: usize = 6;

    /// A raw pointer that may cross into rayon tasks; every task writes a
    /// disjoint region.
    #[derive(Clone, Copy)]
    struct SendPtr(*mut f32);
    // SAFETY: used only to hand disjoint output regions to rayon tasks.
    unsafe impl Send for SendPtr {}
    unsafe impl Sync for SendPtr {}

    impl SendPtr {
        /// The pointer (a method, so closures capture the whole `SendPtr`).
        fn get(self) -> *mut f32 {
            self.0
        }
    }

    /// Derived sizes of one stride-1 unpadded convolution.
    #[derive(Clone, Copy)]
    struct Wide {
        /// Input positions per channel (H·W).
        hw: usize,
        /// Computed wide positions: (OH−1)·W + OW.
        p: usize,
        /// Taps per input channel (K·K).
        taps: usize,
        /// Front pad of the gradient buffer: (K−1)·W + (K−1).
        pad: usize,
    }

    impl Wide {
        fn new(g: &ConvGeom) -> Self {
            Self {
                hw: g.h * g.w,
                p: (g.oh - 1) * g.w + g.ow,
                taps: g.k * g.k,
                pad: (g.k - 1) * g.w + (g.k - 1),
            }
        }

        /// Offsets of the taps in the input, row-major over (ky, kx).
        fn tap_offsets(&self, g: &ConvGeom) -> Vec<usize> {
            (0..g.k)
                .flat_map(|ky| (0..g.k).map(move |kx| ky * g.w + kx))
                .collect()
        }

        /// Length of one channel of the padded gradient buffer.
        fn gstride(&self) -> usize {
            self.pad + self.hw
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
        /// Input channels, `cstride` apart.
        inp: *const f32,
        cstride: usize,
        c_in: usize,
        /// Tap offsets added to the position.
        taps: &'a [usize],
        /// Weights `[c_in][taps][j_total]`.
        wt: &'a [f32],
        j_total: usize,
        /// Per-output-channel bias, or empty.
        bias: &'a [f32],
        relu: bool,
        /// Output rows `ostride` apart, `positions` computed per row.
        out: SendPtr,
        ostride: usize,
        positions: usize,
    }

    /// `out[j, p] = relu?(bias[j] + Σ_c Σ_t wt[c][t][j] · inp[c, p + taps[t]])`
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
        let wt = op.wt.as_ptr();
        let ntaps = op.taps.len();
        for c in 0..op.c_in {
            let xc = op.inp.add(c * op.cstride + p0);
            for (t, &off) in op.taps.iter().enumerate() {
                let xs = xc.add(off);
                let mut xv = [_mm512_setzero_ps(); NU];
                for u in 0..NU {
                    xv[u] = _mm512_maskz_loadu_ps(masks[u], xs.add(16 * u));
                }
                let wp = wt.add((c * ntaps + t) * op.j_total + j0);
                for (j, row) in acc.iter_mut().enumerate() {
                    let wb = _mm512_set1_ps(*wp.add(j));
                    for u in 0..NU {
                        row[u] = _mm512_fmadd_ps(xv[u], wb, row[u]);
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (j, row) in acc.iter().enumerate() {
            let o = op.out.0.add((j0 + j) * op.ostride + p0);
            for u in 0..NU {
                let v = if op.relu {
                    _mm512_max_ps(row[u], zero)
                } else {
                    row[u]
                };
                _mm512_mask_storeu_ps(o.add(16 * u), masks[u], v);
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
        for pt in tiles {
            let p0 = pt * 16 * NU;
            let mut j0 = 0;
            while j0 < op.j_total {
                let nj = NO.min(op.j_total - j0);
                tap_tile_dyn(op, j0, nj, p0);
                j0 += nj;
            }
        }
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

    /// `relu?(conv(x, w) + b)` for a whole batch (stride 1, no padding);
    /// returns `[batch, c_out, oh, ow]`.
    pub(crate) fn forward(g: &ConvGeom, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f32> {
        let wide = Wide::new(g);
        let taps = wide.tap_offsets(g);
        let wt = transpose_forward(g, w);
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let mut y = vec![0.0f32; g.batch * out_len];
        if y.is_empty() {
            return y;
        }
        let ntiles = position_tiles(wide.p);
        let run = |x_b: &[f32], out: *mut f32, tiles: std::ops::Range<usize>| {
            let op = TapConv {
                inp: x_b.as_ptr(),
                cstride: wide.hw,
                c_in: g.c_in,
                taps: &taps,
                wt: &wt,
                j_total: g.c_out,
                bias: b,
                relu,
                out: SendPtr(out),
                ostride: wide.p,
                positions: wide.p,
            };
            // SAFETY: AVX-512F was checked by `supports`; reads stay below
            // `p + tap ≤ H·W − 1` in each channel (masked beyond `wide.p`),
            // writes stay in `[0, wide.p)` of each of the `c_out` rows of
            // the `c_out · wide.p` scratch `out` points to.
            unsafe { tap_conv(&op, tiles) }
        };
        if g.batch == 1 && rayon::current_num_threads() > 1 {
            // acting: split the positions of the one sample across threads
            let mut scratch = vec![0.0f32; g.c_out * wide.p];
            let out = SendPtr(scratch.as_mut_ptr());
            let chunks = rayon::current_num_threads() * 2;
            let per = ntiles.div_ceil(chunks).max(1);
            (0..ntiles.div_ceil(per)).into_par_iter().for_each(|i| {
                run(x, out.get(), i * per..((i + 1) * per).min(ntiles));
            });
            compact_rows(g, &scratch, wide.p, &mut y);
            return y;
        }
        let per = samples_per_task(g.batch);
        y.par_chunks_mut(per * out_len)
            .zip(x.par_chunks(per * in_len))
            .for_each(|(ys, xs)| {
                let mut scratch = vec![0.0f32; g.c_out * wide.p];
                for (y_b, x_b) in ys.chunks_mut(out_len).zip(xs.chunks(in_len)) {
                    run(x_b, scratch.as_mut_ptr(), 0..ntiles);
                    compact_rows(g, &scratch, wide.p, y_b);
                }
            });
        y
    }

    /// Copies the valid positions of wide rows (`stride` apart) into the
    /// compact `[c, oh, ow]` output of one sample.
    fn compact_rows(g: &ConvGeom, wide: &[f32], stride: usize, y: &mut [f32]) {
        for (o, yo) in y.chunks_mut(g.oh * g.ow).enumerate() {
            let src = &wide[o * stride..];
            for (oy, row) in yo.chunks_mut(g.ow).enumerate() {
                row.copy_from_slice(&src[oy * g.w..oy * g.w + g.ow]);
            }
        }
    }

    fn samples_per_task(batch: usize) -> usize {
        let threads = rayon::current_num_threads().max(1);
        let tasks = (4 * threads).min(batch.max(1));
        batch.div_ceil(tasks).max(1)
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
            let mut sum = 0.0f32;
            for oy in 0..g.oh {
                let row = &mut dst[wide.pad + oy * g.w..wide.pad + (oy + 1) * g.w];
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
                sum += super::super::conv_cpu::sum_f32(&row[..g.ow]);
            }
            dst[wide.pad + g.oh * g.w..].fill(0.0);
            if let Some(db) = db.as_deref_mut() {
                db[o] += sum;
            }
        }
    }

    /// The operands of the weight-gradient tiles of one sample.
    struct DwConv<'a> {
        /// `G[o, PAD + p]`, channels `gstride` apart.
        gbuf: &'a [f32],
        gstride: usize,
        pad: usize,
        /// The input sample, channels `hw` apart.
        x: &'a [f32],
        hw: usize,
        taps: &'a [usize],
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
        let ntaps = op.taps.len();
        let gp: [*const f32; NJ] =
            std::array::from_fn(|j| op.gbuf.as_ptr().add((o0 + j) * op.gstride + op.pad));
        let xp: [*const f32; NM] = std::array::from_fn(|i| {
            let m = m0 + i;
            op.x.as_ptr().add((m / ntaps) * op.hw + op.taps[m % ntaps])
        });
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

    /// Gradients of `relu?(conv(x, w) + b)` (stride 1, no padding) given its
    /// output `y` and output gradient `dy`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward(
        g: &ConvGeom,
        x: &[f32],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        relu: bool,
        need: GradMask,
    ) -> ConvGrads {
        let wide = Wide::new(g);
        let taps = wide.tap_offsets(g);
        // input-gradient taps: PAD − tap, paired with the reversed weights
        let dx_taps: Vec<usize> = taps.iter().rev().map(|&t| wide.pad - t).collect();
        let wdt = if need.dx {
            transpose_backward(g, w)
        } else {
            Vec::new()
        };
        let (in_len, out_len) = (g.in_len(), g.out_len());
        let m_total = g.c_in * wide.taps;
        let dw_len = if need.dw { g.c_out * m_total } else { 0 };
        let db_len = if need.db { g.c_out } else { 0 };
        let gs = wide.gstride();
        let per = samples_per_task(g.batch);
        let dx_tiles = position_tiles(wide.hw);

        let work = |first: usize, dx_chunk: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
            let n = per.min(g.batch - first);
            let mut dw = vec![0.0f32; dw_len];
            let mut db = vec![0.0f32; db_len];
            let mut gbuf = vec![0.0f32; g.c_out * gs];
            let mut dx_iter = dx_chunk.map(|d| d.chunks_mut(in_len));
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
                    let op = DwConv {
                        gbuf: &gbuf,
                        gstride: gs,
                        pad: wide.pad,
                        x: &x[s * in_len..(s + 1) * in_len],
                        hw: wide.hw,
                        taps: &taps,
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
                            // reads of x below `P + tap ≤ H·W` (masked beyond).
                            unsafe { dw_tile_dyn(&op, &mut dw, o0, nj, m0, nm) };
                            m0 += nm;
                        }
                        o0 += nj;
                    }
                }
                if let Some(dx_b) = dx_iter.as_mut().and_then(|it| it.next()) {
                    let op = TapConv {
                        inp: gbuf.as_ptr(),
                        cstride: gs,
                        c_in: g.c_out,
                        taps: &dx_taps,
                        wt: &wdt,
                        j_total: g.c_in,
                        bias: &[],
                        relu: false,
                        out: SendPtr(dx_b.as_mut_ptr()),
                        ostride: wide.hw,
                        positions: wide.hw,
                    };
                    // SAFETY: AVX-512F checked; reads at `q + PAD − tap` lie in
                    // `[0, PAD + H·W)` of each G channel; writes in `[0, H·W)`
                    // of each of the `c_in` rows of this sample's dx.
                    unsafe { tap_conv(&op, 0..dx_tiles) };
                }
            }
            (dw, db)
        };

        let mut dx = need.dx.then(|| vec![0.0f32; g.batch * in_len]);
        let partials: Vec<(Vec<f32>, Vec<f32>)> = match dx.as_mut() {
            Some(dx) if !dx.is_empty() => dx
                .par_chunks_mut(per * in_len)
                .enumerate()
                .map(|(i, d)| work(i * per, Some(d)))
                .collect(),
            _ => (0..g.batch.div_ceil(per))
                .into_par_iter()
                .map(|i| work(i * per, None))
                .collect(),
        };
        let mut dw = need.dw.then(|| vec![0.0f32; dw_len]);
        let mut db = need.db.then(|| vec![0.0f32; db_len]);
        for (pw, pb) in &partials {
            if let Some(dw) = dw.as_mut() {
                dw.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
            }
            if let Some(db) = db.as_mut() {
                db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
            }
        }
        ConvGrads { dx, dw, db }
    }
}
