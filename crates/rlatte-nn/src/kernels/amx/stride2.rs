//! The stride-2 kernels: the forward and weight gradient as one GEMM over the
//! four parity phases of a sample ([`Phases`]).

use super::*;

/// A stride-2 unpadded convolution as one GEMM on the tiles.
///
/// The sample is split into its four parity phases, as for the fp32 direct
/// kernels (`direct::staged_sample`): in the phases, tap `(ky, kx)` of
/// output `(oy, ox)` reads phase `(ky mod 2, kx mod 2)` at
/// `(oy + ky/2, ox + kx/2)`, a constant offset `off_t` from the wide
/// position `p = oy·⌈W/2⌉ + ox`. The first layer of an encoder has few
/// channels (9, or 3 per frame), so one tile row of 32 channels would be
/// mostly padding; instead the taps are folded into the contraction
/// (im2col over the phases): operand row `k = t·C₂ + c` (`C₂` = C rounded up
/// to even) is channel c's phases shifted by `off_t`, built by one copy per
/// row. The tiles then see one "tap" with `K = T·C₂` (81 → 96 for 9 channels)
/// and 64-byte-aligned rows.
pub(super) struct Phases {
    /// The sizes of the GEMM: `row = ⌈W/2⌉`, `cp` = `T·C₂` rounded up to
    /// [`CH`], one tap, operand rows of `xlen = p_round` positions.
    pub(super) d: Dims,
    /// Channels rounded up to even.
    pub(super) c2: usize,
    /// Offset of each tap in a channel's phases.
    pub(super) offs: Vec<usize>,
    /// Positions of one channel's four phases.
    pub(super) plen: usize,
    /// Row length of the staged (unshifted) bf16 buffers: `≥ plen` and
    /// `≥ max(offs) + p_round`, so every shifted row is in bounds.
    pub(super) slen: usize,
}

impl Phases {
    pub(super) fn new(g: &ConvGeom) -> Self {
        let (h2, w2) = (g.h.div_ceil(2), g.w.div_ceil(2));
        let hw2 = h2 * w2;
        let p = (g.oh - 1) * w2 + g.ow;
        let p_round = p.next_multiple_of(PB);
        let offs: Vec<usize> = (0..g.k)
            .flat_map(|ky| {
                (0..g.k).map(move |kx| ((ky % 2) * 2 + kx % 2) * hw2 + (ky / 2) * w2 + kx / 2)
            })
            .collect();
        let c2 = g.c_in.next_multiple_of(2);
        let taps = g.k * g.k;
        let plen = 4 * hw2;
        let max_off = offs.iter().copied().max().unwrap_or(0);
        Self {
            d: Dims {
                row: w2,
                hw: plen,
                p_round,
                hw_round: 0,
                taps,
                pad: 0,
                cp: (taps * c2).next_multiple_of(CH),
                op: g.c_out.next_multiple_of(CH),
                xlen: p_round,
                glen: 0,
            },
            c2,
            offs,
            plen,
            slen: (max_off + p_round).max(plen).next_multiple_of(32),
        }
    }

    /// Forward weights `w[o][c][t]` → bf16 `[op][cp]`, column `t·C₂ + c`.
    pub(super) fn pack_weights(&self, g: &ConvGeom, w: &[f32]) -> Aligned<u16> {
        let d = &self.d;
        let mut a = Aligned::zeroed(d.op * d.cp);
        for o in 0..g.c_out {
            for c in 0..g.c_in {
                for t in 0..d.taps {
                    a[o * d.cp + t * self.c2 + c] = bf16(w[(o * g.c_in + c) * d.taps + t]);
                }
            }
        }
        a
    }

    /// `dst[t·n + j][..p_round] = src[j][off_t..][..p_round]` for every tap
    /// t and staged row `j < n` (rows `slen` apart in `src`, `p_round` apart
    /// in `dst`); rows of `dst` past `T·n` are left as they are (zero).
    pub(super) fn shifted_rows<E: Copy>(&self, src: &[E], n: usize, dst: &mut [E]) {
        let len = self.d.p_round;
        for (t, &off) in self.offs.iter().enumerate() {
            for j in 0..n {
                let from = &src[j * self.slen + off..j * self.slen + off + len];
                dst[(t * n + j) * len..(t * n + j + 1) * len].copy_from_slice(from);
            }
        }
    }
}

/// [`forward`] for stride 2 (see [`Phases`]).
pub(super) fn forward_s2<T: InputElem>(
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f32> {
    let ph = Phases::new(g);
    let d = &ph.d;
    let wa = ph.pack_weights(g, w);
    let (in_len, out_len) = (g.in_len(), g.out_len());
    if g.batch * out_len == 0 {
        return Vec::new();
    }
    let per = super::super::samples_per_task(g.batch);
    let one_tap = [0usize];
    let fill = |y: &mut [std::mem::MaybeUninit<f32>]| {
        y.par_chunks_mut(per * out_len)
            .zip(x.par_chunks(per * in_len))
            .for_each(|(ys, xs)| {
                let mut staged = Vec::new();
                // channel pairs of the phases, then shifted per tap
                let mut pairs = Aligned::<u32>::zeroed(ph.c2 / 2 * ph.slen);
                let mut xb = Aligned::<u32>::zeroed(d.cp / 2 * d.xlen);
                let mut scratch = Aligned::<f32>::zeroed(d.op * d.p_round);
                let mut compact = Aligned::<f32>::zeroed(out_len);
                // SAFETY: `supports` checked AMX.
                let _tiles = unsafe { Tiles::load() };
                for (y_b, x_b) in ys.chunks_mut(out_len).zip(xs.chunks(in_len)) {
                    let phases =
                        super::super::direct::staged_sample(CpuIsa::Avx512, g, x_b, &mut staged);
                    pack_channel_pairs(phases, g.c_in, ph.plen, &mut pairs, ph.slen, 0);
                    ph.shifted_rows(&pairs, ph.c2 / 2, &mut xb);
                    let op = TapGemm {
                        a: &wa,
                        m_pad: d.op,
                        k_pad: d.cp,
                        b: &xb,
                        blen: d.xlen,
                        taps: &one_tap,
                        positions: d.p_round,
                    };
                    // SAFETY: tiles loaded; one tap at offset 0, p_round = xlen.
                    unsafe { op.run(&mut scratch) };
                    // SAFETY: `supports` checked AVX-512F.
                    unsafe { finish_forward(g, d, &scratch, b, relu, &mut compact, y_b) };
                }
            });
    };
    // SAFETY: the chunks cover `y`; `finish_forward` writes every element of
    // each sample's `[c_out, oh, ow]`.
    unsafe { super::super::written_by(g.batch * out_len, f32::NAN, fill) }
}

/// [`backward`] for stride 2 (see [`Phases`]): weight and bias gradients
/// only (the caller adds the fp32 input gradient when `need.dx`).
pub(super) fn backward_s2<T: InputElem>(
    g: &ConvGeom,
    x: &[T],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    let need = GradMask { dx: false, ..need };
    let ph = Phases::new(g);
    let d = &ph.d;
    let (in_len, out_len) = (g.in_len(), g.out_len());
    let per = super::super::samples_per_task(g.batch);
    let one_tap = [0usize];
    let sized = |on: bool, len: usize| if on { len } else { 0 };
    let work = |first: usize, _: Option<&mut [f32]>| -> (Aligned<f32>, Vec<f32>) {
        let n = per.min(g.batch - first);
        let mut s = BackScratch {
            g_dx: Aligned::zeroed(0),
            g_dw: Aligned::zeroed(sized(need.dw, d.p_round / 2 * d.op)),
            g_rows: Aligned::zeroed(sized(need.dw, g.c_out * d.p_round)),
            x_dw: Aligned::zeroed(sized(need.dw, d.cp * d.xlen)),
            dx_out: Aligned::zeroed(0),
            dw_acc: Aligned::zeroed(sized(need.dw, d.cp * d.op)),
            db: vec![0.0; sized(need.db, g.c_out)],
        };
        if !(need.dw || need.db) {
            return (s.dw_acc, s.db);
        }
        let mut staged = Vec::new();
        let mut rows = Aligned::<u16>::zeroed(sized(need.dw, ph.c2 * ph.slen));
        // SAFETY: `supports` checked AMX.
        let _tiles = unsafe { Tiles::load() };
        for smp in first..first + n {
            let dy_b = &dy[smp * out_len..(smp + 1) * out_len];
            let y_b = &y[smp * out_len..(smp + 1) * out_len];
            // SAFETY: `supports` checked AVX-512F/BW/BF16.
            unsafe { build_grad(g, d, dy_b, y_b, relu, &mut s, need) };
            if need.dw {
                let x_b = &x[smp * in_len..(smp + 1) * in_len];
                let phases =
                    super::super::direct::staged_sample(CpuIsa::Avx512, g, x_b, &mut staged);
                for (c, row) in phases.chunks(ph.plen).enumerate() {
                    to_bf16(row, &mut rows[c * ph.slen..c * ph.slen + ph.plen]);
                }
                ph.shifted_rows(&rows, ph.c2, &mut s.x_dw);
                let op = DwGemm {
                    x: &s.x_dw,
                    cp: d.cp,
                    xlen: d.xlen,
                    g: &s.g_dw,
                    op: d.op,
                    taps: &one_tap,
                    positions: d.p_round,
                };
                // SAFETY: tiles loaded; one tap at offset 0, p_round = xlen.
                unsafe { op.run(&mut s.dw_acc) };
            }
        }
        (s.dw_acc, s.db)
    };
    let partials = super::super::conv_cpu::per_task(g.batch, per, in_len, None, work);
    let (dw, db) = sum_partials(g, d, ph.c2, &partials, need);
    ConvGrads { dx: None, dw, db }
}
