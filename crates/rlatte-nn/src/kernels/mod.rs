//! Convolution entry point used by every conv layer of rlatte, and the place
//! where the fast CPU kernels plug in.
//!
//! [`conv2d`] is the one function layers call. How it computes is part of
//! its arguments: [`ConvParams::compute`] (a [`Compute`]: precision and
//! [`Kernels`]), carried by the layer that calls it; there is no
//! process-wide switch. On the CPU with f32 tensors and fast kernels it
//! runs a candle custom op (`conv_op`) whose forward and backward are our own
//! im2col + sgemm kernels (`conv_cpu`), with the bias and ReLU fused and no
//! input gradient when [`ConvParams::input_grad`] is false. On other devices
//! and dtypes it falls back to [`reference_conv2d`] (candle's own ops), so a
//! `cuda` build keeps working. [`adam_step`] and [`polyak`] are fused
//! optimiser passes over raw f32 buffers. [`on_workers`] runs a batch-1
//! forward pass on the rayon pool, so its many short parallel regions fork
//! from a worker.
//!
//! Unpadded K×K convolutions of stride 1 and 2 (K > 1) run, with
//! [`Kernels::Fast`], the direct kernels of `direct` instead, in AVX-512 or AVX2 + FMA: no im2col, no
//! col2im (except deep layers with few output positions, which the im2col
//! path runs faster, several samples per GEMM).
//!
//! For world models: [`conv_transpose2d`] / [`conv_transpose2d_bias`] (the
//! transposed convolution as the adjoint convolution's im2col/col2im + sgemm,
//! bias and ReLU fused) and [`elu`] (one fused pass each way).
//!
//! Every kernel picks its instruction set at run time through `isa`
//! ([`cpu_isa`]), which the environment variable `RLATTE_CPU_ISA`
//! (`avx2`, `avx512`, `amx`, `portable`) and [`set_cpu_isa_cap`] can cap
//! below what the CPU has, to run and measure the AVX2 kernels on an AVX-512
//! machine.
//!
//! The sgemm comes from the `gemm` crate with its `x86-v4` feature: AVX-512
//! micro-kernels chosen at run time when the CPU has them, AVX2/FMA or
//! portable code otherwise; its choice follows the CPU, not the cap (see
//! `sgemm`). Nothing here needs `target-cpu=native`.

#[cfg(target_arch = "x86_64")]
mod amx;
mod chain;
mod compute;
mod conv_cpu;
mod conv_op;
mod conv_transpose;
mod conv_transpose_chain;
mod dense;
mod direct;
mod elu;
pub(crate) mod fast_exp;
mod gru;
mod im2col;
mod isa;
mod optim;
pub(crate) mod sgemm;
mod winograd;
mod workers;

use candle_core::{DType, Result, Tensor};

pub use chain::{conv_chain, ChainLayer};
pub use compute::{Compute, ConvPrecision, Kernels};
use conv_op::FastConv2d;
pub use conv_transpose::{conv_transpose2d, conv_transpose2d_bias};
pub use conv_transpose_chain::{conv_transpose2d_chain, TransposeLayer};
pub use direct::direct_kernels_available;
pub(crate) use direct::pointwise;
pub use elu::elu;
pub use gru::gru_update;
use im2col::ConvGeom;
pub(crate) use isa::vector_isa;
pub use isa::{
    cpu_isa, cpu_isa_cap, cpu_isa_env_cap, detected_cpu_isa, set_cpu_isa_cap, CpuIsa, CPU_ISA_ENV,
};
pub use optim::{adam_step, adam_step_tensors, polyak, polyak_tensors, AdamStep, LengthMismatch};
pub use workers::on_workers;

/// A raw pointer that may cross into rayon tasks; every task writes a
/// disjoint region of what it points to.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: used only to hand disjoint output regions to rayon tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// The pointer (a method, so closures capture the whole `SendPtr`).
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// An element type the direct kernels read a convolution's input in: `f32`,
/// or raw `u8` pixels, converted to f32 as each sample is phase-split (the
/// first layers: a quarter of the memory traffic of an f32 observation
/// batch, and no conversion pass over the whole batch).
pub(crate) trait InputElem: Copy + Send + Sync + Into<f32> {
    /// The slice itself when it is f32.
    fn as_f32(s: &[Self]) -> Option<&[f32]>;
    /// The slice itself when it is u8.
    fn as_u8(s: &[Self]) -> Option<&[u8]>;
}

impl InputElem for f32 {
    fn as_f32(s: &[f32]) -> Option<&[f32]> {
        Some(s)
    }
    fn as_u8(_: &[f32]) -> Option<&[u8]> {
        None
    }
}

impl InputElem for u8 {
    fn as_f32(_: &[u8]) -> Option<&[f32]> {
        None
    }
    fn as_u8(s: &[u8]) -> Option<&[u8]> {
        Some(s)
    }
}

/// Static parameters of one 2-D convolution (square kernel, NCHW layout).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvParams {
    /// Stride in both spatial dimensions.
    pub stride: usize,
    /// Zero padding on each side in both spatial dimensions.
    pub padding: usize,
    /// Apply ReLU to the output (fused where the kernel supports it).
    pub relu: bool,
    /// Whether the input needs a gradient. False for the first layer, whose
    /// input is the observation: the kernel then skips that backward pass.
    pub input_grad: bool,
    /// Precision and kernels ([`Compute::default`]: fp32, fast kernels).
    pub compute: Compute,
}

/// `relu?(conv2d(x, w) + b)` for `x: [B, C_in, H, W]`, `w: [C_out, C_in, K, K]`,
/// `b: [C_out]`, differentiable with respect to `x`, `w` and `b`.
///
/// With ReLU, the gradient passes where the output is positive (PyTorch's
/// convention; candle's own `relu` also passes it where the pre-activation is
/// exactly zero, a measure-zero difference).
///
/// `x` may also be `u8` (raw pixels, for a first layer): where the direct
/// kernels take it (see [`accepts_u8_input`]) they convert each sample as
/// they read it; everywhere else it is converted to `w`'s dtype first. The
/// values are the same either way.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: ConvParams) -> Result<Tensor> {
    conv2d_at(vector_isa(), x, w, b, p)
}

/// [`conv2d`] with the fp32 kernels of `isa` (lowered to what the CPU has):
/// one level for the u8 decision and the op.
fn conv2d_at(
    isa: CpuIsa,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: ConvParams,
) -> Result<Tensor> {
    let geometry = fast_geometry(x, w, b, p, isa);
    if x.dtype() == DType::U8 && geometry.is_none() {
        return conv2d_at(isa, &u8_converted(x, w)?, w, b, p);
    }
    match geometry {
        Some(geom) => {
            let op = FastConv2d {
                geom,
                relu: p.relu,
                input_grad: p.input_grad,
                precision: p.compute.precision,
                direct: p.compute.kernels.direct(),
                winograd: p.compute.kernels.winograd(),
                isa,
            };
            let x = if p.input_grad {
                x.contiguous()?
            } else {
                x.detach().contiguous()?
            };
            let w = w.contiguous()?;
            let b = match b {
                Some(b) => b.contiguous()?,
                None => Tensor::zeros(geom.c_out, DType::F32, w.device())?,
            };
            x.apply_op3(&w, &b, op)
        }
        None => reference_conv2d(x, w, b, p),
    }
}

/// Whether [`ConvPrecision::Bf16`] really runs bf16 on this CPU (AMX-BF16
/// present and the tile state granted by the kernel).
pub fn bf16_convs_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        amx::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The convolution kernels this process runs, as recorded next to every
/// result: which instruction set the fast convolutions use and which
/// arithmetic they actually run (a requested [`ConvPrecision::Bf16`] runs fp32
/// where the CPU has no AMX-BF16).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelsInUse {
    /// The instruction set of the fast convolutions.
    pub isa: ConvIsa,
    /// The precision the convolutions run at.
    pub precision: ConvPrecision,
    /// Whether the 3×3 stride-1 fp32 convolutions run as Winograd
    /// F(2×2, 3×3) ([`Kernels::Winograd`] with the direct kernels available;
    /// the layer's geometry and batch decide per op).
    pub winograd: bool,
}

/// Instruction set of the fast convolutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvIsa {
    /// bf16 on the AMX tiles (with AVX-512 for the rest).
    Amx,
    /// The AVX-512 direct kernels (fp32).
    Avx512,
    /// The AVX2 + FMA direct kernels (fp32).
    Avx2,
    /// im2col and the `gemm` crate's own runtime-dispatched GEMM.
    Im2colGemm,
    /// candle's own conv2d ([`Kernels::Reference`]).
    Reference,
}

impl std::fmt::Display for ConvIsa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ConvIsa::Amx => "amx",
            ConvIsa::Avx512 => "avx512",
            ConvIsa::Avx2 => "avx2",
            ConvIsa::Im2colGemm => "im2col-gemm",
            ConvIsa::Reference => "candle",
        })
    }
}

/// What the convolutions of a layer built with `compute` run on this CPU
/// (at the instruction-set level in force, [`cpu_isa`]). With
/// [`Kernels::Reference`] that is candle's own conv2d, reported as
/// [`ConvIsa::Reference`].
pub fn kernels_in_use(compute: Compute) -> KernelsInUse {
    if !compute.kernels.fast() {
        return KernelsInUse {
            isa: ConvIsa::Reference,
            precision: ConvPrecision::F32,
            winograd: false,
        };
    }
    let bf16 = compute.precision == ConvPrecision::Bf16 && bf16_convs_available();
    let isa = if bf16 {
        ConvIsa::Amx
    } else if compute.kernels.direct() && direct_kernels_available() {
        if vector_isa() >= CpuIsa::Avx512 {
            ConvIsa::Avx512
        } else {
            ConvIsa::Avx2
        }
    } else {
        ConvIsa::Im2colGemm
    };
    KernelsInUse {
        isa,
        precision: if bf16 {
            ConvPrecision::Bf16
        } else {
            ConvPrecision::F32
        },
        winograd: !bf16
            && compute.kernels.winograd()
            && matches!(isa, ConvIsa::Avx2 | ConvIsa::Avx512),
    }
}

/// `x · wᵀ + b` for `x: [m, k]`, `w: [n, k]`, `b: [n]`: the product of
/// [`crate::Linear`]. On the CPU with f32 operands and fast `kernels` it
/// runs our dense op: the inner dimension split across threads when the
/// output is small, dot products for a batch of a few rows, and only the
/// gradients that are needed. Otherwise ([`Kernels::Reference`], other
/// devices and dtypes) candle's `matmul`.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>, kernels: Kernels) -> Result<Tensor> {
    linear_then(x, w, b, kernels, false)
}

/// `elu(x · wᵀ + b)`: [`linear`] followed by [`elu`], as one op (one pass
/// and one autograd node fewer) where [`linear`] runs our dense op; the
/// same values and gradients as the two ops.
pub fn linear_elu(x: &Tensor, w: &Tensor, b: Option<&Tensor>, kernels: Kernels) -> Result<Tensor> {
    linear_then(x, w, b, kernels, true)
}

fn linear_then(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    kernels: Kernels,
    then_elu: bool,
) -> Result<Tensor> {
    let fast = kernels.fast()
        && x.rank() == 2
        && [Some(x), Some(w), b]
            .into_iter()
            .flatten()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if fast {
        let zero;
        let b = match b {
            Some(b) => b,
            None => {
                zero = Tensor::zeros(w.dim(0)?, DType::F32, w.device())?;
                &zero
            }
        };
        return if then_elu {
            dense::dense_elu(x, w, b)
        } else {
            dense::dense(x, w, b)
        };
    }
    let y = match x.rank() {
        2 => x.matmul(&w.t()?)?,
        _ => x.broadcast_matmul(&w.t()?)?,
    };
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    if then_elu {
        elu(&y)
    } else {
        Ok(y)
    }
}

/// Samples per rayon task for work split over a batch: a few tasks per
/// thread, so a core slowed by other work is balanced out.
pub(crate) fn samples_per_task(batch: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let tasks = (4 * threads).min(batch.max(1));
    batch.div_ceil(tasks).max(1)
}

/// `len` copies of `value`, written by all threads. For the large buffers of
/// the fused ops: a serial `vec![0.0; n]` of a 20 MB map is a memset on one
/// core (the allocator hands back reused, dirty memory) while the other core
/// waits.
pub(crate) fn par_filled<T: Copy + Send + Sync>(len: usize, value: T) -> Vec<T> {
    use rayon::prelude::*;
    let mut v = Vec::with_capacity(len);
    v.spare_capacity_mut()
        .par_chunks_mut(1 << 15)
        .for_each(|c| c.fill(std::mem::MaybeUninit::new(value)));
    // SAFETY: the loop above initialised all `len` elements of the capacity
    unsafe { v.set_len(len) };
    v
}

/// `len` elements written by `fill` straight into fresh memory: no zero-fill
/// for outputs that a kernel overwrites in full. Debug builds (the tests)
/// first fill the memory with `poison` (NaN for floats), so an element that
/// `fill` misses shows up as a test failure rather than as stale data.
///
/// # Safety
/// `fill` must initialise every element of the slice it is given.
pub(crate) unsafe fn written_by<T: Copy>(
    len: usize,
    poison: T,
    fill: impl FnOnce(&mut [std::mem::MaybeUninit<T>]),
) -> Vec<T> {
    let mut v = Vec::with_capacity(len);
    if cfg!(debug_assertions) {
        v.spare_capacity_mut()[..len].fill(std::mem::MaybeUninit::new(poison));
    }
    fill(&mut v.spare_capacity_mut()[..len]);
    // SAFETY: the caller's `fill` initialised all `len` elements
    unsafe { v.set_len(len) };
    v
}

/// Whether [`conv2d`] takes the fast path for these operands at `isa`, and
/// its geometry.
fn fast_geometry(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: ConvParams,
    isa: CpuIsa,
) -> Option<ConvGeom> {
    if !p.compute.kernels.fast() {
        return None;
    }
    let cpu = x.device().is_cpu() && w.device().is_cpu() && b.is_none_or(|b| b.device().is_cpu());
    let f32s = w.dtype() == DType::F32 && b.is_none_or(|b| b.dtype() == DType::F32);
    let input = matches!(x.dtype(), DType::F32 | DType::U8);
    if !cpu || !f32s || !input {
        return None;
    }
    let (batch, c_in, h, wd) = x.dims4().ok()?;
    let (c_out, c_in_w, kh, kw) = w.dims4().ok()?;
    if c_in != c_in_w || kh != kw {
        return None;
    }
    if let Some(b) = b {
        if b.dims() != [c_out] {
            return None;
        }
    }
    let geom = ConvGeom::new(batch, c_in, h, wd, c_out, kh, p.stride, p.padding)?;
    (x.dtype() == DType::F32 || u8_geometry(&geom, p, isa)).then_some(geom)
}

/// A u8 input `x` converted for weights `w`: to their dtype, or to f32 when
/// they are not a float type.
pub(crate) fn u8_converted(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dt = if w.dtype().is_float() {
        w.dtype()
    } else {
        DType::F32
    };
    x.to_dtype(dt)
}

/// Whether the direct kernels take a u8 input of this geometry: stride 2
/// (the input is phase-split, and converted, sample by sample anyway) and no
/// input gradient, at `isa` (AVX2 or better).
fn u8_geometry(g: &ConvGeom, p: ConvParams, isa: CpuIsa) -> bool {
    !p.input_grad && g.stride == 2 && p.compute.kernels.direct() && direct::supports(g, isa)
}

/// Whether [`conv2d`] runs a `u8` input `x` as it is (the direct kernels,
/// converting each sample as they read it) rather than converting the whole
/// tensor to f32 first: CPU, fast kernels (`p.compute`), stride 2, no input gradient,
/// AVX2 + FMA or better ([`cpu_isa`]). Either way the result is the same.
pub fn accepts_u8_input(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: ConvParams) -> bool {
    x.dtype() == DType::U8 && fast_geometry(x, w, b, p, vector_isa()).is_some()
}

/// Whether [`conv2d`] would run the fast CPU kernels for these operands
/// (rather than fall back to [`reference_conv2d`]).
pub fn uses_fast_path(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: ConvParams) -> bool {
    fast_geometry(x, w, b, p, vector_isa()).is_some()
}

/// FLOPs of the forward pass of a convolution (multiply-add = 2, bias and
/// ReLU not counted), for benchmarks: `x: [batch, c_in, h, w]`,
/// `w: [c_out, c_in, k, k]`. `None` if the shapes form no convolution.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_flops(
    batch: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Option<f64> {
    ConvGeom::new(batch, c_in, h, w, c_out, k, stride, padding).map(|g| g.forward_flops())
}

/// The same computation with candle's own ops: the reference that fast kernels
/// are tested against, and the path on devices without a custom kernel.
pub fn reference_conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: ConvParams,
) -> Result<Tensor> {
    let x = if p.input_grad { x.clone() } else { x.detach() };
    let mut y = x.conv2d(w, p.padding, p.stride, 1, 1)?;
    if let Some(b) = b {
        y = y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)?;
    }
    if p.relu {
        y = y.relu()?;
    }
    Ok(y)
}
