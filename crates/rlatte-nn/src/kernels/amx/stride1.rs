//! The stride-1 kernels: forward (with the bias/ReLU compaction and
//! non-temporal stores), and the input and weight gradients.

use super::*;

/// [`forward`] for stride 1.
pub(super) fn forward_s1(g: &ConvGeom, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f32> {
    let d = Dims::new(g);
    let taps = d.tap_offsets(g);
    let wa = pack_forward_weights(g, &d, w);
    let (in_len, out_len) = (g.in_len(), g.out_len());
    if g.batch * out_len == 0 {
        return Vec::new();
    }
    let per = super::super::samples_per_task(g.batch);
    let fill = |y: &mut [std::mem::MaybeUninit<f32>]| {
        y.par_chunks_mut(per * out_len)
            .zip(x.par_chunks(per * in_len))
            .for_each(|(ys, xs)| {
                let mut xb = Aligned::<u32>::zeroed(d.cp / 2 * d.xlen);
                let mut scratch = Aligned::<f32>::zeroed(d.op * d.p_round);
                let mut compact = Aligned::<f32>::zeroed(out_len);
                // SAFETY: `supports` checked AMX.
                let _tiles = unsafe { Tiles::load() };
                for (y_b, x_b) in ys.chunks_mut(out_len).zip(xs.chunks(in_len)) {
                    pack_channel_pairs(x_b, g.c_in, d.hw, &mut xb, d.xlen, 0);
                    let op = TapGemm {
                        a: &wa,
                        m_pad: d.op,
                        k_pad: d.cp,
                        b: &xb,
                        blen: d.xlen,
                        taps: &taps,
                        positions: d.p_round,
                    };
                    // SAFETY: tiles loaded; p_round + max tap ≤ H·W + 31 < xlen.
                    unsafe { op.run(&mut scratch) };
                    // SAFETY: `supports` checked AVX-512F.
                    unsafe { finish_forward(g, &d, &scratch, b, relu, &mut compact, y_b) };
                }
            });
    };
    // SAFETY: the chunks cover `y`; `finish_forward` writes every element of
    // each sample's `[c_out, oh, ow]`.
    unsafe { super::super::written_by(g.batch * out_len, f32::NAN, fill) }
}

/// The valid wide positions of `scratch` (`[op][p_round]`) plus bias, ReLU'd,
/// into the compact `[c_out, oh, ow]` output `y` of one sample, through
/// `compact` (one sample, in cache) and non-temporal stores: `y` is a
/// batch-sized map, read back only after the whole batch is done, so
/// streaming it saves the read-for-ownership of every line.
///
/// # Safety
/// AVX-512F available (for the vectorised loops).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn finish_forward(
    g: &ConvGeom,
    d: &Dims,
    scratch: &[f32],
    b: &[f32],
    relu: bool,
    compact: &mut [f32],
    y: &mut [std::mem::MaybeUninit<f32>],
) {
    use std::arch::x86_64::*;
    let ohw = g.oh * g.ow;
    assert!(compact.len() >= g.c_out * ohw && scratch.len() >= g.c_out * d.p_round);
    assert!(g.oh == 0 || (g.oh - 1) * d.row + g.ow <= d.p_round);
    let (src, dst) = (scratch.as_ptr(), compact.as_mut_ptr());
    let zero = _mm512_setzero_ps();
    for o in 0..g.c_out {
        let bias = _mm512_set1_ps(b.get(o).copied().unwrap_or(0.0));
        for oy in 0..g.oh {
            let (s_row, d_row) = (o * d.p_round + oy * d.row, o * ohw + oy * g.ow);
            let mut x = 0;
            while x < g.ow {
                let m: u16 = if g.ow - x >= 16 {
                    0xffff
                } else {
                    (1u16 << (g.ow - x)) - 1
                };
                // SAFETY: lanes `< ow − x` of row oy: reads inside channel o's
                // `p_round` wide positions, writes inside its compact rows
                // (asserted above).
                unsafe {
                    let v = _mm512_maskz_loadu_ps(m, src.add(s_row + x));
                    let v = _mm512_add_ps(v, bias);
                    let v = if relu { _mm512_max_ps(v, zero) } else { v };
                    _mm512_mask_storeu_ps(dst.add(d_row + x), m, v);
                }
                x += 16;
            }
        }
    }
    // SAFETY: AVX-512F as above.
    unsafe { stream_store(&compact[..g.c_out * ohw], y) };
}

/// `dst[i] = src[i]` (`dst.len() >= src.len()`, asserted) with
/// non-temporal stores for the 64-byte lines of `dst` that `src` fills, and
/// a store fence after them.
///
/// # Safety
/// AVX-512F available.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn stream_store(src: &[f32], dst: &mut [std::mem::MaybeUninit<f32>]) {
    use std::arch::x86_64::*;
    let n = src.len();
    assert!(dst.len() >= n);
    let (s, d) = (src.as_ptr(), dst.as_mut_ptr().cast::<f32>());
    // elements before the first 64-byte boundary of `dst` (f32-aligned, so
    // a whole number of elements)
    let head = (d.align_offset(64)).min(n);
    let mut i = 0;
    while i < head {
        // SAFETY: i < head ≤ n, inside both slices.
        unsafe { d.add(i).write(*s.add(i)) };
        i += 1;
    }
    while i + 16 <= n {
        // SAFETY: 16 elements from i < n inside both slices; `d + i` is
        // 64-byte aligned (i ≥ head, steps of 16 floats).
        unsafe { _mm512_stream_ps(d.add(i), _mm512_loadu_ps(s.add(i))) };
        i += 16;
    }
    while i < n {
        // SAFETY: i < n, inside both slices.
        unsafe { d.add(i).write(*s.add(i)) };
        i += 1;
    }
    // the streamed lines are weakly ordered: make them visible before the
    // task ends (and another thread reads them)
    _mm_sfence();
}

/// Per-task buffers of [`backward`].
pub(super) struct BackScratch {
    /// Output-channel pairs `[op/2][glen]`, front padded (input gradient).
    pub(super) g_dx: Aligned<u32>,
    /// Position pairs `[p_round/2][op]` (weight gradient).
    pub(super) g_dw: Aligned<u32>,
    /// The masked output gradient as bf16 wide rows `[c_out][p_round]`
    /// (staging for `g_dw`).
    pub(super) g_rows: Aligned<u16>,
    /// The input as bf16 rows `[cp][xlen]` (weight gradient).
    pub(super) x_dw: Aligned<u16>,
    /// Input-gradient tile output `[cp][hw_round]`.
    pub(super) dx_out: Aligned<f32>,
    /// Weight-gradient accumulators `[taps][cp][op]`.
    pub(super) dw_acc: Aligned<f32>,
    /// Bias gradient.
    pub(super) db: Vec<f32>,
}

/// [`backward`] for stride 1.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward_s1(
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    let d = Dims::new(g);
    let taps = d.tap_offsets(g);
    let dx_taps: Vec<usize> = taps.iter().map(|&t| d.pad - t).collect();
    let wd = if need.dx {
        pack_input_grad_weights(g, &d, w)
    } else {
        Aligned::zeroed(0)
    };
    let (in_len, out_len) = (g.in_len(), g.out_len());
    let per = super::super::samples_per_task(g.batch);

    let work = |first: usize,
                dx_chunk: Option<&mut [std::mem::MaybeUninit<f32>]>|
     -> (Aligned<f32>, Vec<f32>) {
        let n = per.min(g.batch - first);
        let mut s = BackScratch {
            g_dx: if need.dx {
                Aligned::zeroed(d.op / 2 * d.glen)
            } else {
                Aligned::zeroed(0)
            },
            g_dw: if need.dw {
                Aligned::zeroed(d.p_round / 2 * d.op)
            } else {
                Aligned::zeroed(0)
            },
            g_rows: if need.dw {
                Aligned::zeroed(g.c_out * d.p_round)
            } else {
                Aligned::zeroed(0)
            },
            x_dw: if need.dw {
                Aligned::zeroed(d.cp * d.xlen)
            } else {
                Aligned::zeroed(0)
            },
            dx_out: if need.dx {
                Aligned::zeroed(d.cp * d.hw_round)
            } else {
                Aligned::zeroed(0)
            },
            dw_acc: if need.dw {
                Aligned::zeroed(d.taps * d.cp * d.op)
            } else {
                Aligned::zeroed(0)
            },
            db: vec![0.0; if need.db { g.c_out } else { 0 }],
        };
        if !(need.dx || need.dw || need.db) {
            return (s.dw_acc, s.db);
        }
        // SAFETY: `supports` checked AMX.
        let _tiles = unsafe { Tiles::load() };
        let mut dx_iter = dx_chunk.map(|c| c.chunks_mut(in_len));
        for smp in first..first + n {
            let dy_b = &dy[smp * out_len..(smp + 1) * out_len];
            let y_b = &y[smp * out_len..(smp + 1) * out_len];
            // SAFETY: `supports` checked AVX-512F/BW/BF16.
            unsafe { build_grad(g, &d, dy_b, y_b, relu, &mut s, need) };
            if need.dw {
                let x_b = &x[smp * in_len..(smp + 1) * in_len];
                for (c, row) in x_b.chunks(d.hw).enumerate() {
                    to_bf16(row, &mut s.x_dw[c * d.xlen..c * d.xlen + d.hw]);
                }
                let op = DwGemm {
                    x: &s.x_dw,
                    cp: d.cp,
                    xlen: d.xlen,
                    g: &s.g_dw,
                    op: d.op,
                    taps: &taps,
                    positions: d.p_round,
                };
                // SAFETY: tiles loaded; p_round + max tap ≤ H·W + 31 < xlen.
                unsafe { op.run(&mut s.dw_acc) };
            }
            if let Some(dx_b) = dx_iter.as_mut().and_then(|it| it.next()) {
                let op = TapGemm {
                    a: &wd,
                    m_pad: d.cp,
                    k_pad: d.op,
                    b: &s.g_dx,
                    blen: d.glen,
                    taps: &dx_taps,
                    positions: d.hw_round,
                };
                // SAFETY: tiles loaded; hw_round + PAD ≤ H·W + 31 + PAD < glen.
                unsafe { op.run(&mut s.dx_out) };
                // every element of this sample's dx is written here (streamed:
                // dx is a batch-sized map, see `finish_forward`)
                for (c, row) in dx_b.chunks_mut(d.hw).enumerate() {
                    let src = &s.dx_out[c * d.hw_round..c * d.hw_round + d.hw];
                    // SAFETY: `supports` checked AVX-512F.
                    unsafe { stream_store(src, row) };
                }
            }
        }
        (s.dw_acc, s.db)
    };

    let mut partials: Vec<(Aligned<f32>, Vec<f32>)> = Vec::new();
    let dx = if need.dx {
        let fill = |dx: &mut [std::mem::MaybeUninit<f32>]| {
            partials = super::super::conv_cpu::per_task(g.batch, per, in_len, Some(dx), work);
        };
        // SAFETY: every task writes all `in_len` values of each of its
        // samples (the copy out of `dx_out` above).
        Some(unsafe { super::super::written_by(g.batch * in_len, f32::NAN, fill) })
    } else {
        partials = super::super::conv_cpu::per_task(g.batch, per, in_len, None, work);
        None
    };
    let (dw, db) = sum_partials(g, &d, d.cp, &partials, need);
    ConvGrads { dx, dw, db }
}

/// The per-task partial gradients of [`backward`] added up: weight-gradient
/// accumulators `acc[(t·rows + c)·op + o]` (`rows` = channel rows per tap) into
/// `dw[o][c][t]`, bias sums into `db` (`None` where not requested).
pub(super) fn sum_partials(
    g: &ConvGeom,
    d: &Dims,
    rows: usize,
    partials: &[(Aligned<f32>, Vec<f32>)],
    need: GradMask,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let mut dw = need.dw.then(|| vec![0.0f32; g.c_out * g.c_in * d.taps]);
    let mut db = need.db.then(|| vec![0.0f32; g.c_out]);
    for (acc, pb) in partials {
        if let Some(dw) = dw.as_mut() {
            for o in 0..g.c_out {
                for c in 0..g.c_in {
                    for t in 0..d.taps {
                        dw[(o * g.c_in + c) * d.taps + t] += acc[(t * rows + c) * d.op + o];
                    }
                }
            }
        }
        if let Some(db) = db.as_mut() {
            db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
        }
    }
    (dw, db)
}

/// Builds this sample's bf16 output-gradient operands in one pass over
/// `dy` (and `y` for the ReLU mask): the output-channel pairs `g_dx` for the
/// input gradient and the rows `g_rows`, transposed to the position pairs
/// `g_dw`, for the weight gradient; adds the bias gradient (fp32 sums of
/// the masked gradient). Positions outside the valid outputs (the wide rows'
/// thrown-away columns, rounding, the input gradient's front pad) are never
/// written, so they stay zero.
///
/// # Safety
/// AVX-512F/BW/BF16 available.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(super) unsafe fn build_grad(
    g: &ConvGeom,
    d: &Dims,
    dy: &[f32],
    y: &[f32],
    relu: bool,
    s: &mut BackScratch,
    need: GradMask,
) {
    use std::arch::x86_64::*;
    let ohw = g.oh * g.ow;
    assert!(dy.len() >= g.c_out * ohw && (!relu || y.len() >= g.c_out * ohw));
    assert!(g.oh == 0 || (g.oh - 1) * d.row + g.ow <= d.p_round);
    assert!(!need.dx || s.g_dx.len() >= d.op / 2 * d.glen && d.pad + d.p_round <= d.glen);
    assert!(!need.dw || s.g_rows.len() >= g.c_out * d.p_round);
    assert!(!need.db || s.db.len() >= g.c_out);
    // word 2i ← channel o0's g[i] (words 0..16 of the conversion), word
    // 2i+1 ← channel o1's (words 16..32), as in `simd::pairs`
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    let zero = _mm512_setzero_ps();
    let (dyp, yp) = (dy.as_ptr(), y.as_ptr());
    let (gdx, grows) = (s.g_dx.as_mut_ptr(), s.g_rows.as_mut_ptr());
    // the masked gradient of 16 positions of channel o from compact index i
    let load = |o: usize, i: usize, m: u16| -> __m512 {
        if o >= g.c_out {
            return zero;
        }
        // SAFETY: lanes `< ow − x` of one compact row of channel o < c_out
        // (asserted above).
        unsafe {
            let v = _mm512_maskz_loadu_ps(m, dyp.add(o * ohw + i));
            if relu {
                let keep = _mm512_mask_cmp_ps_mask::<_CMP_GT_OQ>(
                    m,
                    _mm512_maskz_loadu_ps(m, yp.add(o * ohw + i)),
                    zero,
                );
                _mm512_maskz_mov_ps(keep, v)
            } else {
                v
            }
        }
    };
    for pair in 0..g.c_out.div_ceil(2) {
        let (o0, o1) = (2 * pair, 2 * pair + 1);
        let (mut sum0, mut sum1) = (zero, zero);
        for oy in 0..g.oh {
            let mut x = 0;
            while x < g.ow {
                let m: u16 = if g.ow - x >= 16 {
                    0xffff
                } else {
                    (1u16 << (g.ow - x)) - 1
                };
                let i = oy * g.ow + x;
                let (g0, g1) = (load(o0, i, m), load(o1, i, m));
                sum0 = _mm512_add_ps(sum0, g0);
                sum1 = _mm512_add_ps(sum1, g1);
                // SAFETY: a bit cast of 32 bf16 words.
                let both: __m512i = unsafe { std::mem::transmute(_mm512_cvtne2ps_pbh(g1, g0)) };
                let p = oy * d.row + x;
                // SAFETY (all stores): lanes `< ow − x` of wide position
                // p < p_round, inside pair row `pair < op/2` of `g_dx` (after
                // its front pad) and inside rows o0, o1 < c_out of `g_rows`
                // (asserted above).
                unsafe {
                    if need.dx {
                        let v = _mm512_permutexvar_epi16(idx, both);
                        _mm512_mask_storeu_epi32(gdx.add(pair * d.glen + d.pad + p).cast(), m, v);
                    }
                    if need.dw {
                        let lo = _mm512_castsi512_si256(both);
                        _mm256_mask_storeu_epi16(grows.add(o0 * d.p_round + p).cast(), m, lo);
                        if o1 < g.c_out {
                            let hi = _mm512_extracti64x4_epi64::<1>(both);
                            _mm256_mask_storeu_epi16(grows.add(o1 * d.p_round + p).cast(), m, hi);
                        }
                    }
                }
                x += 16;
            }
        }
        if need.db {
            s.db[o0] += _mm512_reduce_add_ps(sum0);
            if o1 < g.c_out {
                s.db[o1] += _mm512_reduce_add_ps(sum1);
            }
        }
    }
    if need.dw {
        // bf16 rows `[o][p]` are position pairs `[o][p/2]` as dwords;
        // transpose them to `[p/2][o]` in blocks of 16 pairs
        let np = d.p_round / 2;
        assert!(s.g_rows.len() >= g.c_out * d.p_round && s.g_dw.len() >= np * d.op);
        assert!(
            g.c_out <= d.op
                && d.op.next_multiple_of(16) == d.op
                && np * g.c_out < i32::MAX as usize
        );
        let rows = s.g_rows.as_ptr().cast::<i32>();
        let out = s.g_dw.as_mut_ptr();
        // one gather per pair index and block of 16 channels (lanes past
        // c_out masked: their zeros land in the pad channels, which are zero)
        let lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
        let idx = _mm512_mullo_epi32(lane, _mm512_set1_epi32(np as i32));
        for o0 in (0..g.c_out).step_by(16) {
            let n = (g.c_out - o0).min(16);
            let m: u16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            for pp in 0..np {
                // SAFETY: reads dwords `(o0 + j)·np + pp` for `j < n`, i.e.
                // u16 `(o0 + j)·p_round + 2pp (+1)` inside `g_rows`; writes
                // 16 dwords at `pp·op + o0 ≤ (np−1)·op + op − 16` inside
                // `g_dw` (asserted above).
                unsafe {
                    let v = _mm512_mask_i32gather_epi32::<4>(
                        _mm512_setzero_si512(),
                        m,
                        idx,
                        rows.add(o0 * np + pp),
                    );
                    _mm512_storeu_si512(out.add(pp * d.op + o0).cast(), v);
                }
            }
        }
    }
}
