//! The tile unit: the tile configuration, the per-task [`Tiles`] guard that
//! loads and releases it, and the 2×2 block of fp32 accumulator tiles
//! (zero, load, store, one bf16 dot-product step) every AMX kernel is built from.

use super::*;

/// The 64-byte tile configuration: palette 1, all 8 tiles 16 rows × 64 bytes.
#[repr(C, align(64))]
pub(super) struct TileConfig([u8; 64]);

pub(super) static TILE_CONFIG: TileConfig = {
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
pub(super) struct Tiles;

impl Tiles {
    /// Loads [`TILE_CONFIG`] on the current thread.
    ///
    /// # Safety
    /// [`available`] must have returned true.
    pub(super) unsafe fn load() -> Self {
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
pub(super) unsafe fn acc_zero() {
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
pub(super) unsafe fn acc_load(c: [*const f32; 4], stride: usize) {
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
pub(super) unsafe fn acc_store(c: [*mut f32; 4], stride: usize) {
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
pub(super) unsafe fn dot_2x2(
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
