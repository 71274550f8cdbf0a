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
//! Speed (docs/benchmarks.md): about 3× the fp32 `direct` kernels on the
//! encoder's 32→32 3×3 layers. The tile unit is much faster still, but only
//! with 64-byte-aligned tile rows: the tap offsets shift the B rows of the
//! forward and input gradient and the A rows of the weight gradient off the
//! line boundary, which makes those loads several times slower. A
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

mod buffers;
mod gemm;
mod pack;
mod stride1;
mod stride2;
#[cfg(test)]
mod tests;
mod tiles;

use buffers::*;
use gemm::*;
use pack::*;
use stride1::*;
use stride2::*;
use tiles::*;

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
    forward_at(super::isa::vector_isa(), true, g, x, w, b, relu)
}

/// [`forward`] where AMX runs at `isa` (none below AVX-512) and the fp32
/// path, where AMX does not take the geometry, at `isa` with the direct
/// kernels if `direct` (else on im2col + sgemm).
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward_at<T: InputElem>(
    isa: CpuIsa,
    direct: bool,
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f32> {
    if !(isa >= CpuIsa::Avx512 && supports(g)) {
        let fp = super::conv_cpu::fp32_level(isa, direct);
        return match T::as_f32(x) {
            Some(x) => super::conv_cpu::forward(fp, g, x, w, b, relu),
            None if super::direct::supports(g, fp) => super::direct::forward(fp, g, x, w, b, relu)
                .unwrap_or_else(|| super::conv_cpu::forward(fp, g, &to_f32(x), w, b, relu)),
            None => super::conv_cpu::forward(fp, g, &to_f32(x), w, b, relu),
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
    backward_at(super::isa::vector_isa(), true, g, x, w, y, dy, relu, need)
}

/// [`backward`] with AMX and the fp32 path chosen as in [`forward_at`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_at<T: InputElem>(
    isa: CpuIsa,
    direct: bool,
    g: &ConvGeom,
    x: &[T],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    let fp = super::conv_cpu::fp32_level(isa, direct);
    if !(isa >= CpuIsa::Avx512 && supports(g)) {
        return fp32_backward(fp, g, x, w, y, dy, relu, need);
    }
    if g.stride == 2 {
        let mut grads = backward_s2(g, x, y, dy, relu, need);
        if need.dx {
            let dx_only = GradMask {
                dx: true,
                dw: false,
                db: false,
            };
            grads.dx = fp32_backward(fp, g, x, w, y, dy, relu, dx_only).dx;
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
