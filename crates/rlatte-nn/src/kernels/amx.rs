//! Experimental bf16 AMX convolution for unpadded convolutions of stride 1
//! (forward, input gradient, weight gradient) and stride 2 (forward, weight
//! gradient; see [`Phases`]) on raw NCHW slices (f32, or u8 pixels for the
//! first layer), with the same signatures and semantics as the fp32 kernels
//! of `direct`.
//!
//! Inputs are rounded to bf16 (round to nearest even) and multiplied on the
//! AMX tile unit (`TDPBF16PS`) with fp32 accumulation; bias, ReLU and every
//! reduction outside the tiles stay in fp32. Results therefore differ from
//! the fp32 kernels by bf16 rounding (relative max-norm error of a few 1e-3).
//!
//! Like `direct`, positions are indexed "wide" (`p = oy·W + ox`), so a tap
//! `(ky, kx)` is a constant offset `ky·W + kx` and every tile load is one
//! strided `TILELOADD`. Every kernel is a 2×2 block of 16×16 fp32 tiles
//! (`tmm0..3`) fed by two A tiles (`tmm4, 5`) and two B tiles (`tmm6, 7`),
//! each 16 rows × 64 bytes; channel counts are zero-padded to 32.
//! - **forward**: `Y[o, p] = Σ_t Σ_c W_t[o, c] · X[c, p + off_t]`. A = one tap's
//!   weights `[o][c]` (bf16), B = the input as channel pairs
//!   `[c/2][p][2]` (VNNI), C = 16 output channels × 16 wide positions, stored
//!   into wide `[o][p]` rows, then compacted with bias and ReLU.
//! - **input gradient**: the same kernel on the output gradient `G`, front
//!   padded by `PAD = (K−1)·W + (K−1)` and stored as output-channel pairs,
//!   with taps `PAD − off_t` and weights `[c][o]`.
//! - **weight gradient**: `dW_t[c, o] = Σ_p X[c, p + off_t] · G[o, p]`,
//!   contracting over positions: A = the input `[c][p]` (plain bf16 rows),
//!   B = `G` as position pairs `[p/2][o][2]`, C accumulated in memory
//!   `[t][c][o]` across the samples of a task.
//! - **stride 2**: the same forward and weight-gradient kernels with one tap,
//!   on operands whose rows are one channel's parity phases shifted by one
//!   tap's offset (im2col over the phases, [`Phases`]).
//!
//! The activations and input gradients, batch-sized maps, leave through
//! non-temporal stores ([`stream_store`]).
//!
//! Speed (batch 128, 32→32, 3×3, 41×41, 2 threads, shared machine): forward
//! ≈ 12 ms (≈ 290 GFLOP/s), forward + both gradients ≈ 40 ms, about 3× the
//! fp32 `direct` kernels. The tile unit alone reaches ≈ 3 TFLOP/s per core
//! here, but only with 64-byte-aligned tile rows: the tap offsets shift the
//! B rows of the forward and input gradient and the A rows of the weight
//! gradient off the line boundary, which makes those loads ≈ 3× slower. A
//! channels-last layout (one position per 64-byte row) would avoid that, at
//! the price of transposes in the packing.
//!
//! The AMX instructions go through `asm!` (their intrinsics are not stable).
//! [`available`] checks CPUID and asks Linux for the tile-data permission
//! once; without it (or for other geometries) [`forward`] and [`backward`]
//! run the fp32 path of `conv_cpu`, so they are always safe to call. Every
//! rayon task loads the tile configuration itself and releases the tiles when
//! it ends.

use std::arch::asm;

use rayon::prelude::*;

use super::conv_cpu::{ConvGrads, GradMask};
use super::im2col::ConvGeom;
use super::isa::CpuIsa;
use super::InputElem;

/// Whether this CPU and OS can run the AMX bf16 kernels now: CPUID reports
/// AMX-TILE, AMX-BF16 and AVX-512F/BW/BF16 (the conversions), the
/// instruction-set cap allows AMX, and Linux granted this process the
/// tile-data state (asked for once, see `isa`). Never panics.
pub(crate) fn available() -> bool {
    super::isa::amx_allowed()
}

/// Asks Linux (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`) for
/// permission to use the 8 KiB tile-data state, then reads the permitted set
/// back. Process-wide: once granted, every thread may use the tiles.
#[cfg(target_os = "linux")]
pub(crate) fn request_tile_permission() -> bool {
    const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: this arch_prctl request takes an integer feature number and only
    // extends the set of xsave features this process may use.
    let r = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    if r != 0 {
        return false;
    }
    let mut permitted: u64 = 0;
    // SAFETY: ARCH_GET_XCOMP_PERM writes one u64 through the pointer, which
    // points at a live local.
    let r = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_GET_XCOMP_PERM,
            &mut permitted as *mut u64,
        )
    };
    r == 0 && (permitted >> XFEATURE_XTILEDATA) & 1 == 1
}

/// Other systems: no known way to enable the tile state, so no AMX.
#[cfg(not(target_os = "linux"))]
pub(crate) fn request_tile_permission() -> bool {
    false
}

/// Whether the AMX kernels run for `g`: no padding, AMX available, and
/// stride 1, or stride 2 with at least [`S2_MIN_OUT`] output channels.
/// (Stride 2 has no input gradient on the tiles: [`backward`] runs the fp32
/// path when one is asked for.)
pub(crate) fn supports(g: &ConvGeom) -> bool {
    let stride_ok = g.stride == 1 || (g.stride == 2 && g.c_out >= S2_MIN_OUT);
    stride_ok && g.pad == 0 && g.c_in > 0 && available()
}

/// Fewest output channels for which a stride-2 convolution runs on the
/// tiles. Its cost there is mostly the per-sample packing (phase split,
/// shifted rows, compaction), not the tile products, so narrow layers lose:
/// R-LAtte's per-frame 3 → 10 layer (batch 384) measured 1.2–1.4× slower than
/// the fp32 direct kernels, the pixel encoder's 9 → 32 layer 1.4–1.5× faster
/// (`benches/benches/kernels.rs`, `conv_fwd`/`conv_fwdbwd`).
const S2_MIN_OUT: usize = 16;

/// Channel granularity: every channel count is zero-padded to a multiple of
/// this (two 16-row tiles, or one 32-element bf16 tile row).
const CH: usize = 32;
/// Positions per 2×2 tile block (two 16-column B tiles).
const PB: usize = 32;

/// The 64-byte tile configuration: palette 1, all 8 tiles 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

static TILE_CONFIG: TileConfig = {
    let mut b = [0u8; 64];
    b[0] = 1; // palette
    let mut i = 0;
    while i < 8 {
        b[16 + 2 * i] = 64; // colsb (u16, little endian)
        b[48 + i] = 16; // rows
        i += 1;
    }
    TileConfig(b)
};

/// Holds the tile configuration loaded on this thread; releases the tiles
/// when dropped.
struct Tiles;

impl Tiles {
    /// Loads [`TILE_CONFIG`] on the current thread.
    ///
    /// # Safety
    /// [`available`] must have returned true.
    unsafe fn load() -> Self {
        // SAFETY: the caller checked AMX; the config is 64 valid bytes.
        unsafe {
            asm!("ldtilecfg [{cfg}]", cfg = in(reg) TILE_CONFIG.0.as_ptr(), options(nostack, readonly));
        }
        Tiles
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: a `Tiles` exists only after `load` succeeded on AMX hardware.
        unsafe { asm!("tilerelease", options(nostack, nomem)) }
    }
}

/// `tmm0..3 = 0`.
///
/// # Safety
/// The tiles must be configured ([`Tiles`]).
#[inline(always)]
unsafe fn acc_zero() {
    unsafe {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
    }
}

/// Loads `tmm0..3` from four 16×16 fp32 blocks, rows `stride` bytes apart.
///
/// # Safety
/// Tiles configured; each block's 16 rows of 64 bytes readable.
#[inline(always)]
unsafe fn acc_load(c: [*const f32; 4], stride: usize) {
    unsafe {
        asm!(
            "tileloadd tmm0, [{c0} + {s}*1]",
            "tileloadd tmm1, [{c1} + {s}*1]",
            "tileloadd tmm2, [{c2} + {s}*1]",
            "tileloadd tmm3, [{c3} + {s}*1]",
            c0 = in(reg) c[0], c1 = in(reg) c[1], c2 = in(reg) c[2], c3 = in(reg) c[3],
            s = in(reg) stride,
            options(nostack, readonly)
        );
    }
}

/// Stores `tmm0..3` to four 16×16 fp32 blocks, rows `stride` bytes apart.
///
/// # Safety
/// Tiles configured; each block's 16 rows of 64 bytes writable.
#[inline(always)]
unsafe fn acc_store(c: [*mut f32; 4], stride: usize) {
    unsafe {
        asm!(
            "tilestored [{c0} + {s}*1], tmm0",
            "tilestored [{c1} + {s}*1], tmm1",
            "tilestored [{c2} + {s}*1], tmm2",
            "tilestored [{c3} + {s}*1], tmm3",
            c0 = in(reg) c[0], c1 = in(reg) c[1], c2 = in(reg) c[2], c3 = in(reg) c[3],
            s = in(reg) stride,
            options(nostack)
        );
    }
}

/// Loads A tiles at `a0, a1` (rows `sa` bytes apart) and B tiles at `b0, b1`
/// (rows `sb` bytes apart), then `tmm0 += A0·B0, tmm1 += A0·B1,
/// tmm2 += A1·B0, tmm3 += A1·B1` (bf16 pairs, fp32 accumulation).
///
/// # Safety
/// Tiles configured; 16 rows of 64 bytes readable at each of the 4 operands.
#[inline(always)]
unsafe fn dot_2x2(
    a0: *const u8,
    a1: *const u8,
    sa: usize,
    b0: *const u8,
    b1: *const u8,
    sb: usize,
) {
    unsafe {
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0, a1 = in(reg) a1, sa = in(reg) sa,
            b0 = in(reg) b0, b1 = in(reg) b1, sb = in(reg) sb,
            options(nostack, readonly)
        );
    }
}

/// One 64-byte cache line: the unit of [`Aligned`] storage.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

/// Element types for which all-zero bytes are a valid value.
trait Plain: Copy {}
impl Plain for u16 {}
impl Plain for u32 {}
impl Plain for f32 {}

/// A zeroed buffer of `len` elements starting on a 64-byte boundary, so
/// that tile rows at multiples of 64 bytes do not split cache lines (a
/// split row costs the tile loads about 3×).
struct Aligned<T: Plain> {
    lines: Vec<Line>,
    len: usize,
    _elem: std::marker::PhantomData<T>,
}

impl<T: Plain> Aligned<T> {
    fn zeroed(len: usize) -> Self {
        let bytes = len * std::mem::size_of::<T>();
        Self {
            lines: vec![Line([0; 64]); bytes.div_ceil(64)],
            len,
            _elem: std::marker::PhantomData,
        }
    }
}

impl<T: Plain> std::ops::Deref for Aligned<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: `lines` holds at least `len · size_of::<T>()` initialised
        // bytes, 64-byte aligned (≥ T's alignment), and any bytes are a valid
        // `T` (`Plain`).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }
}

impl<T: Plain> std::ops::DerefMut for Aligned<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`, and `&mut self` is unique.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

/// `f32 → bf16` bits, round to nearest even (NaN stays a quiet NaN).
#[inline(always)]
fn bf16(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        ((b >> 16) | 0x40) as u16
    } else {
        (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16
    }
}

/// Derived sizes of one stride-1 unpadded convolution on the tiles (a
/// stride-2 one gets its own from [`Phases::new`]: one tap, K = taps ·
/// channels, no input gradient).
#[derive(Clone, Copy)]
struct Dims {
    /// Row stride of the wide positions (W; ⌈W/2⌉ for stride 2).
    row: usize,
    /// Input positions per channel (H·W; the four phases for stride 2).
    hw: usize,
    /// Computed wide positions (OH−1)·W + OW, rounded up to [`PB`].
    p_round: usize,
    /// H·W rounded up to [`PB`] (input-gradient positions computed).
    hw_round: usize,
    /// Taps K·K.
    taps: usize,
    /// Front pad of the gradient for the input gradient: (K−1)·W + (K−1).
    pad: usize,
    /// Padded input and output channel counts (multiples of [`CH`]).
    cp: usize,
    op: usize,
    /// Positions per row of the input buffers: H·W + [`PB`] rounded up to 32
    /// (so that `p + off_t + 31 < xlen` for every computed `p < p_round`).
    xlen: usize,
    /// Positions per row of the padded gradient buffer: PAD + H·W + [`PB`]
    /// rounded up to 32.
    glen: usize,
}

impl Dims {
    fn new(g: &ConvGeom) -> Self {
        let hw = g.h * g.w;
        let p = (g.oh - 1) * g.w + g.ow;
        let pad = (g.k - 1) * g.w + (g.k - 1);
        Self {
            row: g.w,
            hw,
            p_round: p.next_multiple_of(PB),
            hw_round: hw.next_multiple_of(PB),
            taps: g.k * g.k,
            pad,
            cp: g.c_in.next_multiple_of(CH),
            op: g.c_out.next_multiple_of(CH),
            // multiples of 32 elements: every tile row starts 64-byte aligned
            // unless a tap offset shifts it
            xlen: (hw + PB).next_multiple_of(32),
            glen: (pad + hw + PB).next_multiple_of(32),
        }
    }

    /// Offsets of the taps in the input, row-major over (ky, kx).
    fn tap_offsets(&self, g: &ConvGeom) -> Vec<usize> {
        (0..g.k)
            .flat_map(|ky| (0..g.k).map(move |kx| ky * g.w + kx))
            .collect()
    }
}

/// The operands of one tap convolution on the tiles:
/// `out[m, p] = Σ_t Σ_k a[t][m][k] · b[k/2][p + taps[t]][k%2]`
/// for `m < m_pad`, `p < positions`.
struct TapGemm<'a> {
    /// bf16 `[taps][m_pad][k_pad]`.
    a: &'a [u16],
    m_pad: usize,
    k_pad: usize,
    /// bf16 pairs `[k_pad/2][blen]`.
    b: &'a [u32],
    blen: usize,
    taps: &'a [usize],
    /// fp32 `[m_pad][positions]`.
    positions: usize,
}

impl TapGemm<'_> {
    /// Runs the convolution into `out` (`m_pad × positions` fp32).
    ///
    /// # Safety
    /// Tiles configured ([`Tiles`]). Sizes as documented, multiples of 32,
    /// and `positions − 1 + max(taps) + 16 < blen` (checked, with the slice
    /// lengths, by the asserts).
    unsafe fn run(&self, out: &mut [f32]) {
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
struct DwGemm<'a> {
    /// bf16 `[cp][xlen]`.
    x: &'a [u16],
    cp: usize,
    xlen: usize,
    /// bf16 pairs `[positions/2][op]`.
    g: &'a [u32],
    op: usize,
    taps: &'a [usize],
    positions: usize,
}

impl DwGemm<'_> {
    /// Adds this sample's weight gradient into `acc` (`[taps][cp][op]` fp32).
    ///
    /// # Safety
    /// Tiles configured; sizes multiples of 32 and
    /// `positions + max(taps) <= xlen` (checked by the asserts).
    unsafe fn run(&self, acc: &mut [f32]) {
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

/// Forward weights `w[o][c][t]` → bf16 `[t][op][cp]` (zero-padded).
fn pack_forward_weights(g: &ConvGeom, d: &Dims, w: &[f32]) -> Aligned<u16> {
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
fn pack_input_grad_weights(g: &ConvGeom, d: &Dims, w: &[f32]) -> Aligned<u16> {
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
fn pack_channel_pairs(src: &[f32], c: usize, n: usize, dst: &mut [u32], len: usize, off: usize) {
    for cp in 0..c.div_ceil(2) {
        let r0 = &src[2 * cp * n..(2 * cp + 1) * n];
        let r1 = (2 * cp + 1 < c).then(|| &src[(2 * cp + 1) * n..(2 * cp + 2) * n]);
        let d = &mut dst[cp * len + off..cp * len + off + n];
        // SAFETY: `available` (checked by every caller) includes AVX-512BF16.
        unsafe { simd::pairs(r0, r1, d) };
    }
}

/// `dst[i] = bf16(src[i])` for `i < src.len()`.
fn to_bf16(src: &[f32], dst: &mut [u16]) {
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

/// `relu?(conv(x, w) + b)` for a whole batch (stride 1 or 2, no padding),
/// bf16 products with fp32 accumulation; returns `[batch, c_out, oh, ow]`.
/// `x` is f32, or raw u8 pixels (exact in bf16). Other geometries, or no
/// AMX, run the fp32 path.
#[cfg(test)]
pub(crate) fn forward<T: InputElem>(
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f32> {
    forward_at(super::isa::vector_isa(), g, x, w, b, relu)
}

/// [`forward`] where the fp32 path (and AMX, below AVX-512) runs at `isa`.
pub(crate) fn forward_at<T: InputElem>(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f32> {
    if !(isa >= CpuIsa::Avx512 && supports(g)) {
        return match T::as_f32(x) {
            Some(x) => super::conv_cpu::forward(isa, g, x, w, b, relu),
            None if super::direct::supports(g, isa) => {
                super::direct::forward(isa, g, x, w, b, relu)
                    .unwrap_or_else(|| super::conv_cpu::forward(isa, g, &to_f32(x), w, b, relu))
            }
            None => super::conv_cpu::forward(isa, g, &to_f32(x), w, b, relu),
        };
    }
    if g.stride == 2 {
        return forward_s2(g, x, w, b, relu);
    }
    match T::as_f32(x) {
        Some(x) => forward_s1(g, x, w, b, relu),
        None => forward_s1(g, &to_f32(x), w, b, relu),
    }
}

/// A whole input as f32 (for the rare u8 input of a path without u8 reads).
fn to_f32<T: InputElem>(x: &[T]) -> Vec<f32> {
    x.iter().map(|&v| v.into()).collect()
}

/// [`forward`] for stride 1.
fn forward_s1(g: &ConvGeom, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f32> {
    let d = Dims::new(g);
    let taps = d.tap_offsets(g);
    let wa = pack_forward_weights(g, &d, w);
    let (in_len, out_len) = (g.in_len(), g.out_len());
    if g.batch * out_len == 0 {
        return Vec::new();
    }
    let per = super::samples_per_task(g.batch);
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
    unsafe { super::written_by(g.batch * out_len, f32::NAN, fill) }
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
unsafe fn finish_forward(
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
unsafe fn stream_store(src: &[f32], dst: &mut [std::mem::MaybeUninit<f32>]) {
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
struct BackScratch {
    /// Output-channel pairs `[op/2][glen]`, front padded (input gradient).
    g_dx: Aligned<u32>,
    /// Position pairs `[p_round/2][op]` (weight gradient).
    g_dw: Aligned<u32>,
    /// The masked output gradient as bf16 wide rows `[c_out][p_round]`
    /// (staging for `g_dw`).
    g_rows: Aligned<u16>,
    /// The input as bf16 rows `[cp][xlen]` (weight gradient).
    x_dw: Aligned<u16>,
    /// Input-gradient tile output `[cp][hw_round]`.
    dx_out: Aligned<f32>,
    /// Weight-gradient accumulators `[taps][cp][op]`.
    dw_acc: Aligned<f32>,
    /// Bias gradient.
    db: Vec<f32>,
}

/// Gradients of `relu?(conv(x, w) + b)` (stride 1 or 2, no padding) given
/// its input `x` (f32 or u8), output `y` and output gradient `dy`: bf16
/// products with fp32 accumulation; the bias gradient is summed in fp32.
/// Other geometries, or no AMX, run the fp32 path; so does the input
/// gradient of a stride-2 convolution (the encoders' first layers need
/// none).
#[cfg(test)]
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
    backward_at(super::isa::vector_isa(), g, x, w, y, dy, relu, need)
}

/// [`backward`] where the fp32 path (and AMX, below AVX-512) runs at `isa`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_at<T: InputElem>(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    if !(isa >= CpuIsa::Avx512 && supports(g)) {
        return fp32_backward(isa, g, x, w, y, dy, relu, need);
    }
    if g.stride == 2 {
        let mut grads = backward_s2(g, x, y, dy, relu, need);
        if need.dx {
            let dx_only = GradMask {
                dx: true,
                dw: false,
                db: false,
            };
            grads.dx = fp32_backward(isa, g, x, w, y, dy, relu, dx_only).dx;
        }
        return grads;
    }
    match T::as_f32(x) {
        Some(x) => backward_s1(g, x, w, y, dy, relu, need),
        None => backward_s1(g, &to_f32(x), w, y, dy, relu, need),
    }
}

/// The fp32 kernels' [`backward`] (the direct kernels read a u8 input as it
/// is where they can).
#[allow(clippy::too_many_arguments)]
fn fp32_backward<T: InputElem>(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    match T::as_f32(x) {
        Some(x) => super::conv_cpu::backward(isa, g, x, w, y, dy, relu, need),
        None if super::direct::supports(g, isa) && !need.dx => {
            super::direct::backward(isa, g, x, w, y, dy, relu, need).unwrap_or_else(|| {
                super::conv_cpu::backward(isa, g, &to_f32(x), w, y, dy, relu, need)
            })
        }
        None => super::conv_cpu::backward(isa, g, &to_f32(x), w, y, dy, relu, need),
    }
}

/// [`backward`] for stride 1.
#[allow(clippy::too_many_arguments)]
fn backward_s1(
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
    let per = super::samples_per_task(g.batch);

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
            partials = super::conv_cpu::per_task(g.batch, per, in_len, Some(dx), work);
        };
        // SAFETY: every task writes all `in_len` values of each of its
        // samples (the copy out of `dx_out` above).
        Some(unsafe { super::written_by(g.batch * in_len, f32::NAN, fill) })
    } else {
        partials = super::conv_cpu::per_task(g.batch, per, in_len, None, work);
        None
    };
    let (dw, db) = sum_partials(g, &d, d.cp, &partials, need);
    ConvGrads { dx, dw, db }
}

/// The per-task partial gradients of [`backward`] added up: weight-gradient
/// accumulators `acc[(t·rows + c)·op + o]` (`rows` = channel rows per tap) into
/// `dw[o][c][t]`, bias sums into `db` (`None` where not requested).
fn sum_partials(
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
unsafe fn build_grad(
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
struct Phases {
    /// The sizes of the GEMM: `row = ⌈W/2⌉`, `cp` = `T·C₂` rounded up to
    /// [`CH`], one tap, operand rows of `xlen = p_round` positions.
    d: Dims,
    /// Channels rounded up to even.
    c2: usize,
    /// Offset of each tap in a channel's phases.
    offs: Vec<usize>,
    /// Positions of one channel's four phases.
    plen: usize,
    /// Row length of the staged (unshifted) bf16 buffers: `≥ plen` and
    /// `≥ max(offs) + p_round`, so every shifted row is in bounds.
    slen: usize,
}

impl Phases {
    fn new(g: &ConvGeom) -> Self {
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
    fn pack_weights(&self, g: &ConvGeom, w: &[f32]) -> Aligned<u16> {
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
    fn shifted_rows<E: Copy>(&self, src: &[E], n: usize, dst: &mut [E]) {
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
fn forward_s2<T: InputElem>(g: &ConvGeom, x: &[T], w: &[f32], b: &[f32], relu: bool) -> Vec<f32> {
    let ph = Phases::new(g);
    let d = &ph.d;
    let wa = ph.pack_weights(g, w);
    let (in_len, out_len) = (g.in_len(), g.out_len());
    if g.batch * out_len == 0 {
        return Vec::new();
    }
    let per = super::samples_per_task(g.batch);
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
                    let phases = super::direct::staged_sample(CpuIsa::Avx512, g, x_b, &mut staged);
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
    unsafe { super::written_by(g.batch * out_len, f32::NAN, fill) }
}

/// [`backward`] for stride 2 (see [`Phases`]): weight and bias gradients
/// only (the caller adds the fp32 input gradient when `need.dx`).
fn backward_s2<T: InputElem>(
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
    let per = super::samples_per_task(g.batch);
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
                let phases = super::direct::staged_sample(CpuIsa::Avx512, g, x_b, &mut staged);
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
    let partials = super::conv_cpu::per_task(g.batch, per, in_len, None, work);
    let (dw, db) = sum_partials(g, d, ph.c2, &partials, need);
    ConvGrads { dx: None, dw, db }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// f64 reference forward: `relu?(conv(x, w) + b)` (no padding).
    fn ref_forward(g: &ConvGeom, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f64> {
        let (k, t_n) = (g.k, g.k * g.k);
        let mut y = vec![0.0f64; g.batch * g.out_len()];
        for n in 0..g.batch {
            for o in 0..g.c_out {
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        let mut s = b[o] as f64;
                        for c in 0..g.c_in {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                    let xv = x[((n * g.c_in + c) * g.h + iy) * g.w + ix];
                                    let wv = w[(o * g.c_in + c) * t_n + ky * k + kx];
                                    s += xv as f64 * wv as f64;
                                }
                            }
                        }
                        if relu {
                            s = s.max(0.0);
                        }
                        y[((n * g.c_out + o) * g.oh + oy) * g.ow + ox] = s;
                    }
                }
            }
        }
        y
    }

    /// f64 reference gradients `(dx, dw, db)`, the ReLU mask taken from `y`.
    #[allow(clippy::needless_range_loop)] // index arithmetic mirrors the maths
    fn ref_backward(
        g: &ConvGeom,
        x: &[f32],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        relu: bool,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (k, t_n) = (g.k, g.k * g.k);
        let mut dx = vec![0.0f64; g.batch * g.in_len()];
        let mut dw = vec![0.0f64; g.c_out * g.c_in * t_n];
        let mut db = vec![0.0f64; g.c_out];
        for n in 0..g.batch {
            for o in 0..g.c_out {
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        let i = ((n * g.c_out + o) * g.oh + oy) * g.ow + ox;
                        let gv = if relu && y[i] <= 0.0 {
                            0.0
                        } else {
                            dy[i] as f64
                        };
                        db[o] += gv;
                        for c in 0..g.c_in {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                    let xi = ((n * g.c_in + c) * g.h + iy) * g.w + ix;
                                    let wi = (o * g.c_in + c) * t_n + ky * k + kx;
                                    dx[xi] += gv * w[wi] as f64;
                                    dw[wi] += gv * x[xi] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
        (dx, dw, db)
    }

    /// Relative max-norm error `max|a − r| / max|r|`.
    fn rel_err(a: &[f32], r: &[f64]) -> f64 {
        assert_eq!(a.len(), r.len());
        let scale = r.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-30);
        let diff = a
            .iter()
            .zip(r)
            .fold(0.0f64, |m, (&a, &r)| m.max((a as f64 - r).abs()));
        diff / scale
    }

    fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
    }

    /// Checks forward and all three gradients of one stride-1 shape against
    /// the f64 reference (see [`check_strided`]).
    fn check(batch: usize, c_in: usize, h: usize, w: usize, c_out: usize, k: usize, relu: bool) {
        check_strided(batch, c_in, h, w, c_out, k, 1, relu);
    }

    /// Checks forward and all three gradients of one shape against the f64
    /// reference: within bf16 tolerance, and not within fp32 rounding (so the
    /// bf16 tile path really ran). Stride 2 has no input gradient on the
    /// tiles: its dx is the fp32 path's, within fp32 tolerance.
    #[allow(clippy::too_many_arguments)]
    fn check_strided(
        batch: usize,
        c_in: usize,
        h: usize,
        w: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        relu: bool,
    ) {
        let g = ConvGeom::new(batch, c_in, h, w, c_out, k, stride, 0).expect("valid geometry");
        let seed = (batch * 1_000_003 + c_in * 1009 + h * 101 + w * 7 + c_out * 3 + k) as u64
            + 17 * stride as u64;
        let mut rng = ChaCha8Rng::seed_from_u64(seed + relu as u64);
        let x = random(&mut rng, batch * g.in_len());
        let wt = random(&mut rng, c_out * c_in * k * k);
        let b = random(&mut rng, c_out);
        let dy = random(&mut rng, batch * g.out_len());
        let shape = format!("b{batch} {c_in}→{c_out} k{k} s{stride} {h}×{w} relu={relu}");

        let y_ref = ref_forward(&g, &x, &wt, &b, relu);
        let y = forward(&g, &x, &wt, &b, relu);
        let e_y = rel_err(&y, &y_ref);
        assert!(e_y <= 2e-2, "forward {shape}: rel err {e_y}");

        // the mask comes from the reference output, the same for both sides
        let y32: Vec<f32> = y_ref.iter().map(|&v| v as f32).collect();
        let (dx_ref, dw_ref, db_ref) = ref_backward(&g, &x, &wt, &y32, &dy, relu);
        let need = GradMask {
            dx: true,
            dw: true,
            db: true,
        };
        let grads = backward(&g, &x, &wt, &y32, &dy, relu, need);
        let dx = grads.dx.expect("dx requested");
        let dw = grads.dw.expect("dw requested");
        let db = grads.db.expect("db requested");
        let (e_dx, e_dw, e_db) = (
            rel_err(&dx, &dx_ref),
            rel_err(&dw, &dw_ref),
            rel_err(&db, &db_ref),
        );
        if !available() {
            // No AMX on this CPU/OS: the fp32 kernels run instead, exactly
            // as `conv_cpu` computes, and at fp32 accuracy.
            assert_eq!(
                y,
                super::super::conv_cpu::forward(
                    super::super::isa::vector_isa(),
                    &g,
                    &x,
                    &wt,
                    &b,
                    relu
                ),
                "{shape}"
            );
            let f = super::super::conv_cpu::backward(
                super::super::isa::vector_isa(),
                &g,
                &x,
                &wt,
                &y32,
                &dy,
                relu,
                need,
            );
            assert_eq!(f.dx.as_deref(), Some(dx.as_slice()), "dx {shape}");
            assert_eq!(f.dw.as_deref(), Some(dw.as_slice()), "dw {shape}");
            assert_eq!(f.db.as_deref(), Some(db.as_slice()), "db {shape}");
            for (name, e) in [("forward", e_y), ("dx", e_dx), ("dw", e_dw), ("db", e_db)] {
                assert!(e <= 1e-4, "fp32 fallback {name} {shape}: rel err {e}");
            }
            return;
        }
        let dx_tol = if stride == 1 { 2e-2 } else { 1e-4 };
        assert!(e_dx <= dx_tol, "dx {shape}: rel err {e_dx}");
        assert!(e_dw <= 2e-2, "dw {shape}: rel err {e_dw}");
        // the bias gradient is an fp32 sum
        assert!(e_db <= 1e-4, "db {shape}: rel err {e_db}");
        // bf16 products: well above fp32 rounding (~1e-7)
        let mut bf16_results = vec![("forward", e_y), ("dw", e_dw)];
        if stride == 1 {
            bf16_results.push(("dx", e_dx));
        }
        for (name, e) in bf16_results {
            assert!(e > 1e-5, "{name} {shape}: rel err {e} too small for bf16");
        }

        // only some gradients: the others are None, the requested ones agree
        let part = backward(
            &g,
            &x,
            &wt,
            &y32,
            &dy,
            relu,
            GradMask {
                dx: false,
                dw: true,
                db: false,
            },
        );
        assert!(part.dx.is_none() && part.db.is_none());
        assert_eq!(part.dw.as_deref(), Some(dw.as_slice()), "dw alone {shape}");
        let part = backward(
            &g,
            &x,
            &wt,
            &y32,
            &dy,
            relu,
            GradMask {
                dx: true,
                dw: false,
                db: false,
            },
        );
        assert!(part.dw.is_none() && part.db.is_none());
        assert_eq!(part.dx.as_deref(), Some(dx.as_slice()), "dx alone {shape}");
    }

    #[test]
    fn available_is_stable_and_does_not_panic() {
        let a = available();
        assert_eq!(a, available());
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0)
        assert_eq!(bf16(f32::from_bits(0x3f80_8000)), 0x3f80);
        // just above halfway rounds up
        assert_eq!(bf16(f32::from_bits(0x3f80_8001)), 0x3f81);
        // halfway from an odd mantissa rounds up to even
        assert_eq!(bf16(f32::from_bits(0x3f81_8000)), 0x3f82);
        assert_eq!(bf16(-2.0), 0xc000);
        assert_eq!(bf16(f32::INFINITY), 0x7f80);
        assert!(f32::from_bits((bf16(f32::NAN) as u32) << 16).is_nan());
    }

    // Where AMX is missing, `check` asserts the fp32 fallback instead of the
    // bf16 tolerances (see `check_strided`).
    #[test]
    fn matches_reference_on_encoder_shapes() {
        check(3, 30, 41, 41, 32, 3, true);
        check(3, 32, 41, 41, 32, 3, true);
        check(3, 32, 35, 35, 32, 1, false);
    }

    #[test]
    fn matches_reference_on_odd_shapes() {
        check(1, 3, 9, 11, 10, 3, true);
        check(2, 10, 7, 6, 17, 3, false);
        check(1, 17, 5, 5, 3, 2, true);
        check(2, 33, 8, 9, 40, 3, false);
        check(1, 4, 12, 10, 6, 5, true);
        check(3, 5, 3, 3, 7, 3, false); // one output position
        check(1, 64, 6, 7, 48, 1, true);
    }

    #[test]
    fn matches_reference_with_stride_2() {
        // the encoders' first layers: 9 stacked channels, 3 per frame
        check_strided(3, 9, 84, 84, 32, 3, 2, true);
        check_strided(2, 3, 84, 84, 32, 3, 2, true);
        // odd sizes (uneven phases), odd channels, other kernels
        check_strided(2, 5, 11, 9, 17, 3, 2, false);
        check_strided(1, 2, 10, 13, 33, 2, 2, true);
        check_strided(2, 4, 15, 14, 16, 5, 2, true);
        check_strided(1, 12, 3, 3, 20, 3, 2, false); // one output position
    }

    #[test]
    fn narrow_stride_2_layers_run_fp32() {
        // fewer than S2_MIN_OUT outputs (R-LAtte's per-frame 3 → 10): the
        // fp32 direct kernels, bit for bit, for f32 and u8 inputs
        let g = ConvGeom::new(2, 3, 20, 20, 10, 3, 2, 0).expect("valid geometry");
        assert!(!supports(&g));
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let px: Vec<u8> = (0..2 * g.in_len()).map(|_| rng.gen()).collect();
        let xf: Vec<f32> = px.iter().map(|&v| v as f32).collect();
        let w = random(&mut rng, 10 * 3 * 9);
        let b = random(&mut rng, 10);
        let y = forward(&g, &xf, &w, &b, true);
        assert_eq!(
            y,
            super::super::conv_cpu::forward(super::super::isa::vector_isa(), &g, &xf, &w, &b, true)
        );
        assert_eq!(forward(&g, &px, &w, &b, true), y);
    }

    #[test]
    fn stride_2_reads_u8_pixels_as_their_f32_values() {
        let g = ConvGeom::new(3, 9, 20, 17, 32, 3, 2, 0).expect("valid geometry");
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let px: Vec<u8> = (0..3 * g.in_len()).map(|_| rng.gen()).collect();
        let xf: Vec<f32> = px.iter().map(|&v| v as f32).collect();
        let w: Vec<f32> = random(&mut rng, 32 * 9 * 9)
            .iter()
            .map(|v| v / 255.0)
            .collect();
        let b = random(&mut rng, 32);
        let y = forward(&g, &px, &w, &b, true);
        assert_eq!(y, forward(&g, &xf, &w, &b, true));
        let e = rel_err(&y, &ref_forward(&g, &xf, &w, &b, true));
        if available() {
            assert!(e <= 2e-2 && e > 1e-5, "u8 forward rel err {e}");
        } else {
            // the fp32 fallback
            assert!(e <= 1e-4, "u8 forward (fp32 fallback) rel err {e}");
        }
        let dy = random(&mut rng, 3 * g.out_len());
        let need = GradMask {
            dx: false,
            dw: true,
            db: true,
        };
        let from_u8 = backward(&g, &px, &w, &y, &dy, true, need);
        let from_f32 = backward(&g, &xf, &w, &y, &dy, true, need);
        assert!(from_u8.dx.is_none());
        assert_eq!(from_u8.dw, from_f32.dw);
        assert_eq!(from_u8.db, from_f32.db);
    }

    #[test]
    fn other_geometries_fall_back_to_fp32() {
        // padding: not an AMX geometry, so the fp32 path runs (exact-ish)
        let g = ConvGeom::new(2, 3, 9, 9, 4, 3, 2, 1).expect("valid geometry");
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let x = random(&mut rng, 2 * g.in_len());
        let w = random(&mut rng, 4 * 3 * 9);
        let b = random(&mut rng, 4);
        let y = forward(&g, &x, &w, &b, false);
        let y_ref =
            super::super::conv_cpu::forward(super::super::isa::vector_isa(), &g, &x, &w, &b, false);
        assert_eq!(y, y_ref);
    }
}
