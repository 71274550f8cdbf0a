//! How the numbers of a layer are computed, as a value the layer carries:
//! [`Compute`] (the convolutions' [`ConvPrecision`] and which [`Kernels`] run
//! the convolutions, dense products and fused blocks).
//!
//! A layer keeps the `Compute` it was built with (in its config, e.g.
//! [`crate::Conv2dConfig::compute`], or handed down by the encoder or agent
//! that builds it), and every op it runs takes it as an argument
//! ([`super::ConvParams::compute`], [`super::linear`]). Nothing here is a
//! process-wide switch: two agents in one process may compute differently,
//! and tests of one choice run beside tests of another.
//!
//! The one process-wide setting left is the instruction-set ceiling of
//! `super::isa` (`RLATTE_CPU_ISA`, `set_cpu_isa_cap`): a statement about
//! which instructions the machine may use, like PyTorch's
//! `ATEN_CPU_CAPABILITY`. Under it the kernels run as on a CPU that lacks
//! the capped instructions (below AMX, [`ConvPrecision::Bf16`] runs fp32).

use serde::{Deserialize, Serialize};

/// Arithmetic of the fast CPU convolutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum ConvPrecision {
    /// fp32 everywhere (the default).
    #[default]
    F32,
    /// Experimental: inputs, weights and output gradients rounded to bf16
    /// (round to nearest even), products accumulated in fp32, on the AMX
    /// tile unit, for the unpadded convolutions of stride 1 and those of
    /// stride 2 with at least 16 outputs; bias, ReLU and everything outside
    /// the convolutions stay fp32. Other convolutions, and
    /// CPUs without AMX-BF16 (or a kernel that refuses the tile state), run
    /// fp32. Learning with it was compared with fp32 on short SAC:Pixel
    /// runs and on behaviour cloning (docs/results.md); it stays opt-in.
    Bf16,
}

impl ConvPrecision {
    /// Every precision, the default first.
    pub const ALL: [ConvPrecision; 2] = [ConvPrecision::F32, ConvPrecision::Bf16];

    /// The lower-case name (`f32`, `bf16`), as on command lines.
    pub fn as_str(self) -> &'static str {
        match self {
            ConvPrecision::F32 => "f32",
            ConvPrecision::Bf16 => "bf16",
        }
    }
}

impl std::fmt::Display for ConvPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for ConvPrecision {
    type Err = crate::NnError;

    /// `f32` or `bf16` (any case).
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        ConvPrecision::ALL
            .into_iter()
            .find(|p| p.as_str().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| crate::NnError::InvalidConfig {
                field: "conv_precision",
                reason: format!("unknown precision `{s}`; use f32 or bf16"),
            })
    }
}

/// Which kernels run a layer's convolutions, dense products and fused blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Kernels {
    /// The fast CPU kernels (the default): the direct convolutions where they
    /// fit the geometry and the CPU (AVX2 + FMA or better), im2col + sgemm
    /// elsewhere, our dense op, the fused attention block and conv chain.
    /// On other devices and dtypes the same as [`Kernels::Reference`].
    #[default]
    Fast,
    /// Experimental: like [`Kernels::Fast`], but the 3×3 stride-1 fp32
    /// convolutions of at least 8 channels in and out run as Winograd
    /// F(2×2, 3×3) (2.25× fewer multiplications, 16 matrix products per
    /// layer and pass) where the batch has at least one sample per thread.
    /// On a 2-core AMD EPYC (Zen 3) it ran about as fast as the direct
    /// kernels, not faster (docs/benchmarks.md), so it stays opt-in.
    Winograd,
    /// Like [`Kernels::Fast`], but every convolution on im2col + sgemm (no
    /// direct kernels): the path of a CPU without AVX2, for A/B comparisons
    /// of speed and results.
    Im2col,
    /// candle's own `conv2d` and `matmul` for every convolution and dense
    /// layer, conv stacks layer by layer, and the attention block composed
    /// from its separate ops (whose spatial-softmax product and σ residual
    /// keep their own small fused ops): the reference the fast kernels are
    /// tested against. Ignores [`Compute::precision`] (candle's ops are fp32).
    Reference,
}

impl Kernels {
    /// Every choice, the default first.
    pub const ALL: [Kernels; 4] = [
        Kernels::Fast,
        Kernels::Winograd,
        Kernels::Im2col,
        Kernels::Reference,
    ];

    /// The lower-case name (`fast`, `winograd`, `im2col`, `reference`).
    pub fn as_str(self) -> &'static str {
        match self {
            Kernels::Fast => "fast",
            Kernels::Winograd => "winograd",
            Kernels::Im2col => "im2col",
            Kernels::Reference => "reference",
        }
    }

    /// Whether the fast CPU kernels may run (anything but `Reference`).
    pub fn fast(self) -> bool {
        self != Kernels::Reference
    }

    /// Whether the direct convolution kernels may run (`Fast` and
    /// `Winograd`; the geometry and the CPU decide the rest).
    pub fn direct(self) -> bool {
        matches!(self, Kernels::Fast | Kernels::Winograd)
    }

    /// Whether the Winograd convolutions may run (`Winograd` only; the
    /// geometry, the precision and the CPU decide the rest).
    pub fn winograd(self) -> bool {
        self == Kernels::Winograd
    }
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Kernels {
    type Err = crate::NnError;

    /// `fast`, `winograd`, `im2col` or `reference` (any case).
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        Kernels::ALL
            .into_iter()
            .find(|k| k.as_str().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| crate::NnError::InvalidConfig {
                field: "kernels",
                reason: format!("unknown kernels `{s}`; use fast, winograd, im2col or reference"),
            })
    }
}

/// How a layer's numbers are computed (not what is computed): carried by
/// the layer's configuration and fixed when an op is built, so its forward
/// and backward agree. `Compute::default()` is fp32 on the fast kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Compute {
    /// Arithmetic of the convolutions.
    pub precision: ConvPrecision,
    /// Which kernels run.
    pub kernels: Kernels,
}

impl Compute {
    /// fp32 on the fast kernels (the default).
    pub const F32: Compute = Compute {
        precision: ConvPrecision::F32,
        kernels: Kernels::Fast,
    };

    /// The experimental bf16 convolutions on the fast kernels.
    pub const BF16: Compute = Compute {
        precision: ConvPrecision::Bf16,
        kernels: Kernels::Fast,
    };

    /// candle's own convolutions and products ([`Kernels::Reference`]).
    pub const REFERENCE: Compute = Compute {
        precision: ConvPrecision::F32,
        kernels: Kernels::Reference,
    };

    /// This compute with another precision.
    pub fn with_precision(self, precision: ConvPrecision) -> Self {
        Compute { precision, ..self }
    }

    /// This compute with other kernels.
    pub fn with_kernels(self, kernels: Kernels) -> Self {
        Compute { kernels, ..self }
    }
}
