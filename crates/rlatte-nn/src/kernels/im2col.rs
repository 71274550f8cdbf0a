//! Convolution geometry and the im2col / col2im transforms between an NCHW
//! sample and the `[C_in·K·K, OH·OW]` patch matrix the GEMMs work on.

use super::CpuIsa;

/// Shapes of one 2-D convolution with a square kernel (NCHW, one sample).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ConvGeom {
    pub batch: usize,
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub c_out: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub oh: usize,
    pub ow: usize,
}

impl ConvGeom {
    /// Geometry for `x: [batch, c_in, h, w]` and `w: [c_out, c_in, k, k]`, or
    /// `None` when the shapes do not form a valid convolution.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        batch: usize,
        c_in: usize,
        h: usize,
        w: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Option<Self> {
        if stride == 0 || k == 0 || h + 2 * pad < k || w + 2 * pad < k {
            return None;
        }
        let oh = (h + 2 * pad - k) / stride + 1;
        let ow = (w + 2 * pad - k) / stride + 1;
        Some(Self {
            batch,
            c_in,
            h,
            w,
            c_out,
            k,
            stride,
            pad,
            oh,
            ow,
        })
    }

    /// Elements of one input sample.
    pub fn in_len(&self) -> usize {
        self.c_in * self.h * self.w
    }

    /// Elements of one output sample.
    pub fn out_len(&self) -> usize {
        self.c_out * self.oh * self.ow
    }

    /// Output positions of one sample.
    pub fn out_hw(&self) -> usize {
        self.oh * self.ow
    }

    /// Rows of the patch matrix (= columns of the weight matrix).
    pub fn kdim(&self) -> usize {
        self.c_in * self.k * self.k
    }

    /// A 1×1, stride-1, unpadded convolution: the patch matrix is the input.
    pub fn is_pointwise(&self) -> bool {
        self.k == 1 && self.stride == 1 && self.pad == 0
    }

    /// FLOPs of the forward pass (multiply-add = 2), bias and ReLU not counted.
    pub fn forward_flops(&self) -> f64 {
        2.0 * (self.batch * self.c_out * self.kdim() * self.out_hw()) as f64
    }

    /// For output index `o` along one axis and kernel tap `t`, the input index,
    /// if it lies inside the (unpadded) input of length `len`.
    #[inline]
    fn src(&self, o: usize, t: usize, len: usize) -> Option<usize> {
        let i = (o * self.stride + t).checked_sub(self.pad)?;
        (i < len).then_some(i)
    }

    /// Range of output indices `o` along an axis of input length `len` whose
    /// source index for tap `t` is inside the input.
    #[inline]
    fn valid_range(&self, t: usize, len: usize, out: usize) -> (usize, usize) {
        // o*s + t - p >= 0  <=>  o >= ceil((p - t) / s)
        let lo = if self.pad > t {
            (self.pad - t).div_ceil(self.stride)
        } else {
            0
        };
        // o*s + t - p <= len - 1  <=>  o <= (len - 1 + p - t) / s
        let hi = if len + self.pad > t {
            ((len - 1 + self.pad - t) / self.stride + 1).min(out)
        } else {
            0
        };
        (lo.min(hi), hi)
    }
}

/// Fill `col` (`[kdim, oh·ow]`, row-major) with the patches of one sample `x`
/// (`[c_in, h, w]`). Out-of-image taps are zero.
pub(crate) fn im2col(g: &ConvGeom, x: &[f32], col: &mut [f32]) {
    im2col_ld(g, x, col, g.out_hw());
}

/// [`im2col`] into a wider matrix: row `r` of this sample's patches is
/// `col[r·ld .. r·ld + oh·ow]` (`ld ≥ oh·ow`), so several samples' patches
/// can sit side by side as one `[kdim, ld]` matrix (pass the slice starting
/// at this sample's first column). The columns in between are not touched.
///
/// Stride 2 reads two neighbouring taps of a kernel row at once (taps `kw`
/// and `kw + 1` take the even and the odd pixels of the same input span, so
/// the pair is one contiguous read split in two, which vectorises); the body
/// is compiled for AVX-512 and AVX2 and picked at run time.
pub(crate) fn im2col_ld(g: &ConvGeom, x: &[f32], col: &mut [f32], ld: usize) {
    #[cfg(target_arch = "x86_64")]
    match super::vector_isa() {
        // SAFETY (both): `vector_isa` is lowered to what the CPU has
        CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { im2col_avx512(g, x, col, ld) },
        CpuIsa::Avx2 => return unsafe { im2col_avx2(g, x, col, ld) },
        CpuIsa::Portable => {}
    }
    im2col_body::<Loops>(g, x, col, ld)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn im2col_avx512(g: &ConvGeom, x: &[f32], col: &mut [f32], ld: usize) {
    im2col_body::<pairs512::Masked>(g, x, col, ld)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn im2col_avx2(g: &ConvGeom, x: &[f32], col: &mut [f32], ld: usize) {
    im2col_body::<Loops>(g, x, col, ld)
}

#[inline(always)]
fn im2col_body<P: PairSplit>(g: &ConvGeom, x: &[f32], col: &mut [f32], ld: usize) {
    let (ohw, k, s) = (g.out_hw(), g.k, g.stride);
    debug_assert!(ld >= ohw);
    for ci in 0..g.c_in {
        let plane = &x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for kh in 0..k {
            let mut kw = 0;
            while kw < k {
                let r = (ci * k + kh) * k + kw;
                let range = g.valid_range(kw, g.w, g.ow);
                let (ow_lo, ow_hi) = range;
                if s == 2 && kw + 1 < k && g.valid_range(kw + 1, g.w, g.ow) == range {
                    let (a, b) = col[r * ld..].split_at_mut(ld);
                    let (row0, row1) = (&mut a[..ohw], &mut b[..ohw]);
                    for oy in 0..g.oh {
                        let span = oy * g.ow..(oy + 1) * g.ow;
                        let (d0, d1) = (&mut row0[span.clone()], &mut row1[span]);
                        let Some(iy) = g.src(oy, kh, g.h) else {
                            d0.fill(0.0);
                            d1.fill(0.0);
                            continue;
                        };
                        for d in [&mut *d0, &mut *d1] {
                            d[..ow_lo].fill(0.0);
                            d[ow_hi..].fill(0.0);
                        }
                        if ow_hi > ow_lo {
                            let n = ow_hi - ow_lo;
                            let ix0 = ow_lo * 2 + kw - g.pad;
                            let src = &plane[iy * g.w + ix0..iy * g.w + ix0 + 2 * n];
                            let (d0, d1) = (&mut d0[ow_lo..ow_hi], &mut d1[ow_lo..ow_hi]);
                            P::deinterleave(src, d0, d1);
                        }
                    }
                    kw += 2;
                    continue;
                }
                let row = &mut col[r * ld..r * ld + ohw];
                for oy in 0..g.oh {
                    let dst = &mut row[oy * g.ow..(oy + 1) * g.ow];
                    let Some(iy) = g.src(oy, kh, g.h) else {
                        dst.fill(0.0);
                        continue;
                    };
                    dst[..ow_lo].fill(0.0);
                    dst[ow_hi..].fill(0.0);
                    if ow_hi > ow_lo {
                        let ix0 = ow_lo * s + kw - g.pad;
                        let src = &plane[iy * g.w..(iy + 1) * g.w];
                        if s == 1 {
                            dst[ow_lo..ow_hi].copy_from_slice(&src[ix0..ix0 + (ow_hi - ow_lo)]);
                        } else {
                            let picked = src[ix0..].iter().step_by(s);
                            for (d, v) in dst[ow_lo..ow_hi].iter_mut().zip(picked) {
                                *d = *v;
                            }
                        }
                    }
                }
                kw += 1;
            }
        }
    }
}

/// The stride-2 pair split of [`im2col_ld`]: a span of `2n` pixels into its
/// even and odd pixels.
trait PairSplit {
    /// `d0[j] = src[2j]`, `d1[j] = src[2j + 1]` (`src.len() = 2·d0.len()`,
    /// `d1.len() = d0.len()`).
    fn deinterleave(src: &[f32], d0: &mut [f32], d1: &mut [f32]);
}

/// [`PairSplit`] as a plain loop (vectorised by the compiler where it can).
struct Loops;

impl PairSplit for Loops {
    #[inline(always)]
    fn deinterleave(src: &[f32], d0: &mut [f32], d1: &mut [f32]) {
        for ((p, a), b) in src.chunks_exact(2).zip(d0).zip(d1) {
            *a = p[0];
            *b = p[1];
        }
    }
}

/// The stride-2 pair add of [`col2im_ld`]: `dst[2j] += a[j]`,
/// `dst[2j + 1] += b[j]`. A plain loop on every level: consecutive calls add
/// into overlapping spans of one row (taps kw and kw + 2), and an AVX-512
/// version with masked loads and stores was slower in the Dreamer step (a
/// masked load right after a masked store to the same bytes is not
/// forwarded).
#[inline(always)]
fn interleave_add(dst: &mut [f32], a: &[f32], b: &[f32]) {
    for ((d, a), b) in dst.chunks_exact_mut(2).zip(a).zip(b) {
        d[0] += *a;
        d[1] += *b;
    }
}

/// [`PairSplit`] with AVX-512 two-source permutes and masked loads and
/// stores, 16 pairs at a time: the rows here are short (5 to 64 pixels), so
/// the scalar remainder of the compiler's loop was most of the work.
#[cfg(target_arch = "x86_64")]
mod pairs512 {
    use std::arch::x86_64::*;

    /// Marker for the masked AVX-512 pair moves.
    pub(super) struct Masked;

    /// The first `n` (≤ 16) lanes.
    #[inline(always)]
    fn first(n: usize) -> __mmask16 {
        ((1u32 << n.min(16)) - 1) as __mmask16
    }

    impl super::PairSplit for Masked {
        #[inline(always)]
        fn deinterleave(src: &[f32], d0: &mut [f32], d1: &mut [f32]) {
            assert!(src.len() == 2 * d0.len() && d1.len() == d0.len());
            debug_assert!(std::arch::is_x86_feature_detected!("avx512f"));
            // SAFETY: `Masked` is used only by functions compiled with
            // AVX-512F (`im2col_avx512`), which run only where the CPU has
            // it; the lengths are checked above.
            unsafe { deinterleave(src, d0, d1) }
        }
    }

    /// See [`super::PairSplit::deinterleave`].
    ///
    /// # Safety
    /// The CPU has AVX-512F; `src.len() = 2·d0.len()`, `d1.len() = d0.len()`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn deinterleave(src: &[f32], d0: &mut [f32], d1: &mut [f32]) {
        // SAFETY: the caller's contract; masked lanes are neither read nor
        // written, and a pointer is formed only when one of its lanes is in
        // bounds
        unsafe {
            let n = d0.len();
            let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
            let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
            let mut j = 0;
            while j < n {
                let m = (n - j).min(16);
                let lo = _mm512_maskz_loadu_ps(first(2 * m), src.as_ptr().add(2 * j));
                let hi = if m > 8 {
                    _mm512_maskz_loadu_ps(first(2 * m - 16), src.as_ptr().add(2 * j + 16))
                } else {
                    _mm512_setzero_ps()
                };
                let k = first(m);
                let e = _mm512_permutex2var_ps(lo, even, hi);
                let o = _mm512_permutex2var_ps(lo, odd, hi);
                _mm512_mask_storeu_ps(d0.as_mut_ptr().add(j), k, e);
                _mm512_mask_storeu_ps(d1.as_mut_ptr().add(j), k, o);
                j += 16;
            }
        }
    }
}

/// Scatter-add the patch-matrix gradient `col` (`[kdim, oh·ow]`) into the
/// input gradient `dx` of one sample (`[c_in, h, w]`); `dx` must be zero (or
/// hold what the result is to be added to) on entry.
pub(crate) fn col2im(g: &ConvGeom, col: &[f32], dx: &mut [f32]) {
    col2im_ld(g, col, dx, g.out_hw());
}

/// [`col2im`] from a wider matrix: this sample's row `r` is
/// `col[r·ld .. r·ld + oh·ow]` (the layout [`im2col_ld`] writes).
pub(crate) fn col2im_ld(g: &ConvGeom, col: &[f32], dx: &mut [f32], ld: usize) {
    #[cfg(target_arch = "x86_64")]
    match super::vector_isa() {
        // SAFETY (both): `vector_isa` is lowered to what the CPU has
        CpuIsa::Avx512 | CpuIsa::Amx => return unsafe { col2im_avx512(g, col, dx, ld) },
        CpuIsa::Avx2 => return unsafe { col2im_avx2(g, col, dx, ld) },
        CpuIsa::Portable => {}
    }
    col2im_body(g, col, dx, ld)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn col2im_avx512(g: &ConvGeom, col: &[f32], dx: &mut [f32], ld: usize) {
    col2im_body(g, col, dx, ld)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn col2im_avx2(g: &ConvGeom, col: &[f32], dx: &mut [f32], ld: usize) {
    col2im_body(g, col, dx, ld)
}

#[inline(always)]
fn col2im_body(g: &ConvGeom, col: &[f32], dx: &mut [f32], ld: usize) {
    let (ohw, k, s) = (g.out_hw(), g.k, g.stride);
    debug_assert!(ld >= ohw);
    for ci in 0..g.c_in {
        let plane = &mut dx[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for kh in 0..k {
            let mut kw = 0;
            while kw < k {
                let r = (ci * k + kh) * k + kw;
                let range = g.valid_range(kw, g.w, g.ow);
                let (ow_lo, ow_hi) = range;
                if ow_hi <= ow_lo {
                    kw += 1;
                    continue;
                }
                let paired = s == 2 && kw + 1 < k && g.valid_range(kw + 1, g.w, g.ow) == range;
                let row = &col[r * ld..r * ld + ohw];
                let next = if paired {
                    &col[(r + 1) * ld..(r + 1) * ld + ohw]
                } else {
                    &[][..]
                };
                for oy in 0..g.oh {
                    let Some(iy) = g.src(oy, kh, g.h) else {
                        continue;
                    };
                    let span = oy * g.ow + ow_lo..oy * g.ow + ow_hi;
                    let src = &row[span.clone()];
                    let ix0 = ow_lo * s + kw - g.pad;
                    let dst = &mut plane[iy * g.w..(iy + 1) * g.w];
                    if paired {
                        // taps kw and kw + 1 add into the even and the odd
                        // pixels of one contiguous span
                        let dst = &mut dst[ix0..ix0 + 2 * src.len()];
                        interleave_add(dst, src, &next[span]);
                    } else if s == 1 {
                        for (d, v) in dst[ix0..ix0 + src.len()].iter_mut().zip(src) {
                            *d += *v;
                        }
                    } else {
                        for (d, v) in dst[ix0..].iter_mut().step_by(s).zip(src) {
                            *d += *v;
                        }
                    }
                }
                kw += if paired { 2 } else { 1 };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// im2col then col2im of all-ones counts how many patches cover each pixel.
    #[test]
    fn col2im_counts_patch_coverage() {
        let g = ConvGeom::new(1, 1, 4, 4, 1, 3, 1, 1).unwrap();
        assert_eq!((g.oh, g.ow), (4, 4));
        let x = vec![1.0f32; 16];
        let mut col = vec![0.0f32; g.kdim() * g.out_hw()];
        im2col(&g, &x, &mut col);
        let ones = vec![1.0f32; col.len()];
        let mut dx = vec![0.0f32; 16];
        col2im(&g, &ones, &mut dx);
        // corners are covered by 4 patches, edges by 6, the inside by 9
        assert_eq!(dx[0], 4.0);
        assert_eq!(dx[1], 6.0);
        assert_eq!(dx[5], 9.0);
        // with all-ones input, each column sums to the number of in-image taps
        let s0: f32 = (0..9).map(|r| col[r * 16]).sum();
        assert_eq!(s0, 4.0);
    }

    #[test]
    fn im2col_stride2_picks_strided_pixels() {
        let g = ConvGeom::new(1, 1, 5, 5, 1, 1, 2, 0).unwrap();
        let x: Vec<f32> = (0..25).map(|v| v as f32).collect();
        let mut col = vec![0.0f32; g.out_hw()];
        im2col(&g, &x, &mut col);
        assert_eq!(col, vec![0.0, 2.0, 4.0, 10.0, 12.0, 14.0, 20.0, 22.0, 24.0]);
    }

    /// `im2col_ld` against the definition, element by element, and
    /// `col2im_ld` as its adjoint (`⟨col2im(c), x⟩ = ⟨c, im2col(x)⟩`), on
    /// geometries where the stride-2 pairing applies to every tap (even
    /// kernels, no padding), to some (odd kernels, padding with unequal tap
    /// ranges) or not at all (stride 1 and 3), written into a wider matrix
    /// whose other columns must stay untouched.
    #[test]
    fn im2col_and_col2im_match_the_definition_on_every_pairing_case() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut cases = 0;
        while cases < 300 {
            let (k, s, pad) = (
                rng.gen_range(1..=6),
                rng.gen_range(1..=3),
                rng.gen_range(0..=2),
            );
            // widths past 32 give stride-2 rows of more than 16 pairs
            let (h, w) = (rng.gen_range(1..=13), rng.gen_range(1..=70));
            let c = rng.gen_range(1..=3);
            let Some(g) = ConvGeom::new(1, c, h, w, 1, k, s, pad) else {
                continue;
            };
            cases += 1;
            let x: Vec<f32> = (0..g.in_len()).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let ld = g.out_hw() + 3;
            let mut col = vec![7.0f32; g.kdim() * ld];
            im2col_ld(&g, &x, &mut col, ld);
            // the plain split (the AVX2 and portable builds) gives the same
            let mut col_loops = vec![7.0f32; g.kdim() * ld];
            im2col_body::<Loops>(&g, &x, &mut col_loops, ld);
            assert_eq!(col, col_loops, "{g:?}");
            for ci in 0..c {
                for kh in 0..k {
                    for kw in 0..k {
                        let r = (ci * k + kh) * k + kw;
                        for oy in 0..g.oh {
                            for ox in 0..g.ow {
                                let iy = (oy * s + kh) as isize - pad as isize;
                                let ix = (ox * s + kw) as isize - pad as isize;
                                let inside =
                                    (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix);
                                let want = if inside {
                                    x[(ci * h + iy as usize) * w + ix as usize]
                                } else {
                                    0.0
                                };
                                assert_eq!(col[r * ld + oy * g.ow + ox], want, "{g:?}");
                            }
                        }
                        assert!(col[r * ld + g.out_hw()..(r + 1) * ld]
                            .iter()
                            .all(|&v| v == 7.0));
                    }
                }
            }
            let cm: Vec<f32> = (0..g.kdim() * ld)
                .map(|_| rng.gen_range(-1.0..1.0))
                .collect();
            let mut dx = vec![0.0f32; g.in_len()];
            col2im_ld(&g, &cm, &mut dx, ld);
            let lhs: f64 = dx.iter().zip(&x).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = (0..g.kdim())
                .flat_map(|r| (0..g.out_hw()).map(move |j| r * ld + j))
                .map(|i| (cm[i] * col[i]) as f64)
                .sum();
            assert!(
                (lhs - rhs).abs() < 1e-4 * (1.0 + rhs.abs()),
                "{g:?}: {lhs} vs {rhs}"
            );
        }
    }
}
