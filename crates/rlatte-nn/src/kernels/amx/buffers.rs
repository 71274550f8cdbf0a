//! Storage for tile operands: 64-byte-aligned zeroed buffers ([`Aligned`] of
//! [`Plain`] elements), the f32 → bf16 rounding, and the padded dimensions
//! ([`Dims`]) of one convolution on the tiles.

use super::*;

/// One 64-byte cache line: the unit of [`Aligned`] storage.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
pub(super) struct Line([u8; 64]);

/// Element types for which all-zero bytes are a valid value.
pub(super) trait Plain: Copy {}
impl Plain for u16 {}
impl Plain for u32 {}
impl Plain for f32 {}

/// A zeroed buffer of `len` elements starting on a 64-byte boundary, so
/// that tile rows at multiples of 64 bytes do not split cache lines (a
/// split row costs the tile loads about 3×).
pub(super) struct Aligned<T: Plain> {
    pub(super) lines: Vec<Line>,
    pub(super) len: usize,
    pub(super) _elem: std::marker::PhantomData<T>,
}

impl<T: Plain> Aligned<T> {
    pub(super) fn zeroed(len: usize) -> Self {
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
pub(super) fn bf16(v: f32) -> u16 {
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
pub(super) struct Dims {
    /// Row stride of the wide positions (W; ⌈W/2⌉ for stride 2).
    pub(super) row: usize,
    /// Input positions per channel (H·W; the four phases for stride 2).
    pub(super) hw: usize,
    /// Computed wide positions (OH−1)·W + OW, rounded up to [`PB`].
    pub(super) p_round: usize,
    /// H·W rounded up to [`PB`] (input-gradient positions computed).
    pub(super) hw_round: usize,
    /// Taps K·K.
    pub(super) taps: usize,
    /// Front pad of the gradient for the input gradient: (K−1)·W + (K−1).
    pub(super) pad: usize,
    /// Padded input and output channel counts (multiples of [`CH`]).
    pub(super) cp: usize,
    pub(super) op: usize,
    /// Positions per row of the input buffers: H·W + [`PB`] rounded up to 32
    /// (so that `p + off_t + 31 < xlen` for every computed `p < p_round`).
    pub(super) xlen: usize,
    /// Positions per row of the padded gradient buffer: PAD + H·W + [`PB`]
    /// rounded up to 32.
    pub(super) glen: usize,
}

impl Dims {
    pub(super) fn new(g: &ConvGeom) -> Self {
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
    pub(super) fn tap_offsets(&self, g: &ConvGeom) -> Vec<usize> {
        (0..g.k)
            .flat_map(|ky| (0..g.k).map(move |kx| ky * g.w + kx))
            .collect()
    }
}
