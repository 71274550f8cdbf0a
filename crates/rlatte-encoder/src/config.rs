//! Encoder configuration (serde, RON): [`EncoderConfig`] selects the SAC-AE
//! `pixel` encoder or the R-LAtte encoder with one of its [`Variant`]s.
//!
//! In RON: `Pixel((num_filters: 32, num_layers: 4, feature_dim: 50, tanh: false))`
//! or `RLatte((variant: Full))`; omitted fields take their defaults. The
//! variant also has kebab-case names (`full`, `stack-then-encode`,
//! `hadamard-before`, `hadamard-after`, `add`, `concat`) through
//! [`std::str::FromStr`] / [`std::fmt::Display`] (CLI flags, file names, logs);
//! serde writes the RON identifier (`StackThenEncode`) and also accepts the
//! kebab-case name where the format allows it (JSON strings; RON does not
//! parse a string where it expects an enum identifier).

use serde::{Deserialize, Serialize};

use crate::error::{EncoderError, Result};

/// Which encoder to build.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum EncoderConfig {
    /// The SAC-AE / RAD pixel encoder (SAC:Pixel baseline).
    Pixel(PixelEncoderConfig),
    /// The R-LAtte attention encoder or one of its ablations.
    RLatte(RLatteConfig),
}

impl Default for EncoderConfig {
    /// R-LAtte, full variant.
    fn default() -> Self {
        EncoderConfig::RLatte(RLatteConfig::default())
    }
}

impl EncoderConfig {
    /// Output feature dimension (the head's width).
    pub fn feature_dim(&self) -> usize {
        match self {
            EncoderConfig::Pixel(c) => c.feature_dim,
            EncoderConfig::RLatte(c) => c.feature_dim,
        }
    }

    /// A short name for logs: `pixel`, or the R-LAtte variant prefixed `rlatte-`.
    pub fn name(&self) -> String {
        match self {
            EncoderConfig::Pixel(c) => format!("pixel-{}", c.num_filters),
            EncoderConfig::RLatte(c) => format!("rlatte-{}", c.variant),
        }
    }
}

/// The SAC-AE / RAD pixel encoder: conv 3k→F 3×3 stride 2, then
/// `num_layers − 1` convs F→F 3×3 stride 1, all ReLU, then the head.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PixelEncoderConfig {
    /// Filters of every conv layer (32; the wide behaviour-cloning variant uses 64).
    pub num_filters: usize,
    /// Number of conv layers (4).
    pub num_layers: usize,
    /// Output features of the head (50).
    pub feature_dim: usize,
    /// Apply tanh after the head's LayerNorm. Off by default, as in RAD
    /// (whose actor and critic build their encoders with `output_logits=True`);
    /// SAC-AE, CURL and DrQ apply it.
    pub tanh: bool,
}

impl Default for PixelEncoderConfig {
    fn default() -> Self {
        Self {
            num_filters: 32,
            num_layers: 4,
            feature_dim: 50,
            tanh: false,
        }
    }
}

/// The R-LAtte encoder: shared per-frame conv p, streams f and g, 1×1 q, v, h,
/// spatial-softmax attention and per-channel σ (see docs/encoders.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RLatteConfig {
    /// Output channels of the per-frame encoder p, per frame (10).
    pub frame_filters: usize,
    /// Filters of the f and g streams and of q, v, h (32).
    pub num_filters: usize,
    /// Conv layers in each of the f and g streams (3).
    pub num_layers: usize,
    /// Output features of the head (50).
    pub feature_dim: usize,
    /// Apply tanh after the head's LayerNorm. Off by default: the paper uses
    /// RAD's head, `Linear → LayerNorm` with no tanh.
    pub tanh: bool,
    /// Full model or one ablation.
    pub variant: Variant,
}

impl Default for RLatteConfig {
    fn default() -> Self {
        Self {
            frame_filters: 10,
            num_filters: 32,
            num_layers: 3,
            feature_dim: 50,
            tanh: false,
            variant: Variant::Full,
        }
    }
}

/// The full R-LAtte model and its five ablations (paper sections 5.4 and 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum Variant {
    /// p per frame, A = softmax(q(x_f) ⊙ x_g), x̂_f = h(A ⊙ v(x_f)), x = x_f + σ ⊙ x̂_f.
    #[default]
    #[serde(alias = "full")]
    Full,
    /// p replaced by one conv over the stacked frames (3k → k·frame_filters, stride 2).
    #[serde(alias = "stack-then-encode")]
    StackThenEncode,
    /// One product, before the softmax: x̂_f = h(softmax(q(x_f) ⊙ x_g)); no v.
    #[serde(alias = "hadamard-before")]
    HadamardBefore,
    /// One product, after the softmax: x̂_f = h(softmax(q(x_g)) ⊙ v(x_f)).
    #[serde(alias = "hadamard-after")]
    HadamardAfter,
    /// x = x_f + x̂_f, no σ.
    #[serde(alias = "add")]
    Add,
    /// x = [x_f ; x̂_f] on channels (the head takes twice the features); no σ.
    #[serde(alias = "concat")]
    Concat,
}

impl Variant {
    /// Every variant, full model first.
    pub const ALL: [Variant; 6] = [
        Variant::Full,
        Variant::StackThenEncode,
        Variant::HadamardBefore,
        Variant::HadamardAfter,
        Variant::Add,
        Variant::Concat,
    ];

    /// The kebab-case name (`stack-then-encode`, ...).
    pub fn as_str(&self) -> &'static str {
        match self {
            Variant::Full => "full",
            Variant::StackThenEncode => "stack-then-encode",
            Variant::HadamardBefore => "hadamard-before",
            Variant::HadamardAfter => "hadamard-after",
            Variant::Add => "add",
            Variant::Concat => "concat",
        }
    }

    /// Whether the variant has the learnable per-channel σ.
    pub fn has_sigma(&self) -> bool {
        !matches!(self, Variant::Add | Variant::Concat)
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Variant {
    type Err = EncoderError;
    fn from_str(s: &str) -> Result<Self> {
        Variant::ALL
            .into_iter()
            .find(|v| v.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Variant::ALL.iter().map(|v| v.as_str()).collect();
                EncoderError::config(
                    "variant",
                    format!(
                        "unknown variant `{s}`; expected one of {}",
                        names.join(", ")
                    ),
                )
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ron_round_trip_and_defaults() {
        for cfg in [
            EncoderConfig::default(),
            EncoderConfig::Pixel(PixelEncoderConfig {
                num_filters: 64,
                tanh: false,
                ..Default::default()
            }),
            EncoderConfig::RLatte(RLatteConfig {
                variant: Variant::HadamardAfter,
                ..Default::default()
            }),
        ] {
            let s = ron::to_string(&cfg).unwrap();
            let back: EncoderConfig = ron::from_str(&s).unwrap();
            assert_eq!(back, cfg, "{s}");
        }
        let c: EncoderConfig = ron::from_str("RLatte((variant: StackThenEncode))").unwrap();
        assert_eq!(
            c,
            EncoderConfig::RLatte(RLatteConfig {
                variant: Variant::StackThenEncode,
                ..Default::default()
            })
        );
        let c: EncoderConfig = ron::from_str("Pixel(())").unwrap();
        assert_eq!(c, EncoderConfig::Pixel(PixelEncoderConfig::default()));
        assert_eq!(PixelEncoderConfig::default().num_filters, 32);
        assert_eq!(RLatteConfig::default().frame_filters, 10);
    }

    #[test]
    fn unknown_fields_and_variants_are_rejected() {
        assert!(ron::from_str::<EncoderConfig>("Pixel((num_filter: 32))").is_err());
        assert!(ron::from_str::<EncoderConfig>("RLatte((variant: Sideways))").is_err());
        assert!(ron::from_str::<EncoderConfig>("Attention(())").is_err());
    }

    #[test]
    fn kebab_names() {
        for v in Variant::ALL {
            assert_eq!(v.to_string().parse::<Variant>().unwrap(), v);
        }
        assert_eq!(
            "stack-then-encode".parse::<Variant>().unwrap(),
            Variant::StackThenEncode
        );
        let e = "sideways".parse::<Variant>().unwrap_err().to_string();
        assert!(
            e.contains("variant") && e.contains("hadamard-before"),
            "{e}"
        );
        // serde also accepts the kebab-case spelling (e.g. from JSON).
        let v: Variant = serde_json::from_str("\"hadamard-before\"").unwrap();
        assert_eq!(v, Variant::HadamardBefore);
    }
}
