//! Convolution entry point used by every conv layer of rlatte, and (on CPU) the
//! place where fast custom kernels plug in.
//!
//! [`conv2d`] is the one function layers call. On non-CPU devices, and until a
//! faster kernel exists for a case, it uses candle's own ops, so a `cuda` build
//! keeps working.

use candle_core::{Result, Tensor};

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
    /// input is the observation: the kernel may then skip that backward pass.
    pub input_grad: bool,
}

/// `relu?(conv2d(x, w) + b)` for `x: [B, C_in, H, W]`, `w: [C_out, C_in, K, K]`,
/// `b: [C_out]`, differentiable with respect to `x`, `w` and `b`.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: ConvParams) -> Result<Tensor> {
    reference_conv2d(x, w, b, p)
}

/// The same computation with candle's own ops: the reference that fast kernels
/// are tested against, and the path on devices without a custom kernel.
pub fn reference_conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: ConvParams) -> Result<Tensor> {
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
