//! Packing f32 weights and activations into the bf16 tile layouts (plain
//! rows, channel pairs for VNNI), with AVX-512 conversion loops.

use super::*;

/// Forward weights `w[o][c][t]` → bf16 `[t][op][cp]` (zero-padded).
pub(super) fn pack_forward_weights(g: &ConvGeom, d: &Dims, w: &[f32]) -> Aligned<u16> {
    let mut a = Aligned::zeroed(d.taps * d.op * d.cp);
    for o in 0..g.c_out {
        for c in 0..g.c_in {
            for t in 0..d.taps {
                a[(t * d.op + o) * d.cp + c] = bf16(w[(o * g.c_in + c) * d.taps + t]);
            }
        }
    }
    a
}

/// Input-gradient weights `w[o][c][t]` → bf16 `[t][cp][op]` (zero-padded).
pub(super) fn pack_input_grad_weights(g: &ConvGeom, d: &Dims, w: &[f32]) -> Aligned<u16> {
    let mut a = Aligned::zeroed(d.taps * d.cp * d.op);
    for o in 0..g.c_out {
        for c in 0..g.c_in {
            for t in 0..d.taps {
                a[(t * d.cp + c) * d.op + o] = bf16(w[(o * g.c_in + c) * d.taps + t]);
            }
        }
    }
    a
}

/// One sample `[c][n]` (`c` rows of `n`) → bf16 channel pairs
/// `dst[c/2][off + i]` (rows `len` apart). Positions outside
/// `[off, off + n)` and the pad channels are left untouched (zero).
pub(super) fn pack_channel_pairs(
    src: &[f32],
    c: usize,
    n: usize,
    dst: &mut [u32],
    len: usize,
    off: usize,
) {
    for cp in 0..c.div_ceil(2) {
        let r0 = &src[2 * cp * n..(2 * cp + 1) * n];
        let r1 = (2 * cp + 1 < c).then(|| &src[(2 * cp + 1) * n..(2 * cp + 2) * n]);
        let d = &mut dst[cp * len + off..cp * len + off + n];
        // SAFETY: `available` (checked by every caller) includes AVX-512BF16.
        unsafe { simd::pairs(r0, r1, d) };
    }
}

/// `dst[i] = bf16(src[i])` for `i < src.len()`.
pub(super) fn to_bf16(src: &[f32], dst: &mut [u16]) {
    // SAFETY: `available` (checked by every caller) includes AVX-512BF16.
    unsafe { simd::row(src, dst) }
}

/// AVX-512 conversions to bf16 (`VCVTNEPS2BF16`: round to nearest even,
/// denormals flushed to zero).
mod simd {
    use std::arch::x86_64::*;

    /// Lane mask of the first `n ≤ 16` lanes.
    #[inline(always)]
    fn mask(n: usize) -> u16 {
        if n >= 16 {
            0xffff
        } else {
            (1u16 << n) - 1
        }
    }

    /// `dst[i] = bf16(src[i])`.
    ///
    /// # Safety
    /// AVX-512F/BW/BF16 available; `dst.len() >= src.len()` (asserted).
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn row(src: &[f32], dst: &mut [u16]) {
        assert!(dst.len() >= src.len());
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        let mut i = 0;
        while i < src.len() {
            let m = mask(src.len() - i);
            // SAFETY: masked to the `src.len() − i` remaining elements of
            // both slices.
            unsafe {
                let v = _mm512_maskz_loadu_ps(m, s.add(i));
                let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
                _mm256_mask_storeu_epi16(d.add(i).cast(), m, h);
            }
            i += 16;
        }
    }

    /// `dst[i] = bf16(a[i]) | bf16(b[i]) << 16` (`b` absent: zero).
    ///
    /// # Safety
    /// AVX-512F/BW/BF16 available; `b` and `dst` at least as long as `a`
    /// (asserted).
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn pairs(a: &[f32], b: Option<&[f32]>, dst: &mut [u32]) {
        let n = a.len();
        assert!(dst.len() >= n && b.is_none_or(|b| b.len() >= n));
        let d = dst.as_mut_ptr();
        // word 2i ← a[i] (words 0..16 of the conversion), word 2i+1 ← b[i]
        // (words 16..32): one permute interleaves the two halves
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        let mut i = 0;
        while i < n {
            let m = mask(n - i);
            // SAFETY: masked to the `n − i` remaining elements.
            unsafe {
                let lo = _mm512_maskz_loadu_ps(m, a.as_ptr().add(i));
                let hi = match b {
                    Some(b) => _mm512_maskz_loadu_ps(m, b.as_ptr().add(i)),
                    None => _mm512_setzero_ps(),
                };
                let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                let v = _mm512_permutexvar_epi16(idx, both);
                _mm512_mask_storeu_epi32(d.add(i).cast(), m, v);
            }
            i += 16;
        }
    }
}
