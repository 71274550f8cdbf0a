//! [`TapGemm`]: one convolution as a sum over taps of tile GEMMs, the
//! shared inner loop of the forward, input-gradient and stride-2 kernels.

use super::*;

/// The operands of one tap convolution on the tiles:
/// `out[m, p] = Σ_t Σ_k a[t][m][k] · b[k/2][p + taps[t]][k%2]`
/// for `m < m_pad`, `p < positions`.
pub(super) struct TapGemm<'a> {
    /// bf16 `[taps][m_pad][k_pad]`.
    pub(super) a: &'a [u16],
    pub(super) m_pad: usize,
    pub(super) k_pad: usize,
    /// bf16 pairs `[k_pad/2][blen]`.
    pub(super) b: &'a [u32],
    pub(super) blen: usize,
    pub(super) taps: &'a [usize],
    /// fp32 `[m_pad][positions]`.
    pub(super) positions: usize,
}

impl TapGemm<'_> {
    /// Runs the convolution into `out` (`m_pad × positions` fp32).
    ///
    /// # Safety
    /// Tiles configured ([`Tiles`]). Sizes as documented, multiples of 32,
    /// and `positions − 1 + max(taps) + 16 < blen` (checked, with the slice
    /// lengths, by the asserts).
    pub(super) unsafe fn run(&self, out: &mut [f32]) {
        let (m_pad, k_pad, blen, n) = (self.m_pad, self.k_pad, self.blen, self.positions);
        let max_tap = self.taps.iter().copied().max().unwrap_or(0);
        assert!(m_pad % CH == 0 && k_pad % CH == 0 && n % PB == 0);
        assert!(self.a.len() >= self.taps.len() * m_pad * k_pad);
        assert!(self.b.len() >= k_pad / 2 * blen && (n == 0 || n + max_tap <= blen));
        assert!(out.len() >= m_pad * n);
        let (sa, sb, sc) = (k_pad * 2, blen * 4, n * 4);
        let a = self.a.as_ptr();
        let b = self.b.as_ptr();
        let o = out.as_mut_ptr();
        for m0 in (0..m_pad).step_by(32) {
            for p0 in (0..n).step_by(PB) {
                // SAFETY (whole block): every tile below reads 16 rows of 64
                // bytes inside the slices by the asserts above, and writes the
                // 32×32 block `[m0, m0+32) × [p0, p0+32)` of `out`.
                unsafe {
                    acc_zero();
                    for (t, &off) in self.taps.iter().enumerate() {
                        let at = a.add((t * m_pad + m0) * k_pad);
                        for kb in (0..k_pad).step_by(32) {
                            let a0 = at.add(kb);
                            let a1 = a0.add(16 * k_pad);
                            let b0 = b.add((kb / 2) * blen + p0 + off);
                            let b1 = b0.add(16);
                            dot_2x2(a0.cast(), a1.cast(), sa, b0.cast(), b1.cast(), sb);
                        }
                    }
                    let c = o.add(m0 * n + p0);
                    acc_store([c, c.add(16), c.add(16 * n), c.add(16 * n + 16)], sc);
                }
            }
        }
    }
}

/// The operands of the weight gradient of one sample:
/// `acc[t][c][o] += Σ_{p < positions} x[c][p + taps[t]] · g[p/2][o][p%2]`.
pub(super) struct DwGemm<'a> {
    /// bf16 `[cp][xlen]`.
    pub(super) x: &'a [u16],
    pub(super) cp: usize,
    pub(super) xlen: usize,
    /// bf16 pairs `[positions/2][op]`.
    pub(super) g: &'a [u32],
    pub(super) op: usize,
    pub(super) taps: &'a [usize],
    pub(super) positions: usize,
}

impl DwGemm<'_> {
    /// Adds this sample's weight gradient into `acc` (`[taps][cp][op]` fp32).
    ///
    /// # Safety
    /// Tiles configured; sizes multiples of 32 and
    /// `positions + max(taps) <= xlen` (checked by the asserts).
    pub(super) unsafe fn run(&self, acc: &mut [f32]) {
        let (cp, op, xlen, n) = (self.cp, self.op, self.xlen, self.positions);
        let max_tap = self.taps.iter().copied().max().unwrap_or(0);
        assert!(cp % CH == 0 && op % CH == 0 && n % PB == 0);
        assert!(self.x.len() >= cp * xlen && (n == 0 || n + max_tap <= xlen));
        assert!(self.g.len() >= n / 2 * op);
        assert!(acc.len() >= self.taps.len() * cp * op);
        let (sa, sb, sc) = (xlen * 2, op * 4, op * 4);
        let x = self.x.as_ptr();
        let g = self.g.as_ptr();
        let acc = acc.as_mut_ptr();
        for (t, &off) in self.taps.iter().enumerate() {
            for c0 in (0..cp).step_by(32) {
                for o0 in (0..op).step_by(32) {
                    // SAFETY (whole block): the A tiles read rows `c0..c0+32`
                    // of x at positions `< n + max_tap <= xlen`, the B tiles
                    // pairs `< n/2` of g, and the accumulators one 32×32 block
                    // of `acc[t]`, all in bounds by the asserts.
                    unsafe {
                        let c = acc.add((t * cp + c0) * op + o0);
                        let blocks = [c, c.add(16), c.add(16 * op), c.add(16 * op + 16)];
                        acc_load(blocks.map(|p| p as *const f32), sc);
                        for p0 in (0..n).step_by(PB) {
                            let a0 = x.add(c0 * xlen + p0 + off);
                            let a1 = a0.add(16 * xlen);
                            let b0 = g.add((p0 / 2) * op + o0);
                            let b1 = b0.add(16);
                            dot_2x2(a0.cast(), a1.cast(), sa, b0.cast(), b1.cast(), sb);
                        }
                        acc_store(blocks, sc);
                    }
                }
            }
        }
    }
}
