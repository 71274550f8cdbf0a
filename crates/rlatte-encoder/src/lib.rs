//! The SAC-AE pixel encoder, the R-LAtte attention encoder and its ablations, on candle.
//!
//! Build an [`Encoder`] from an [`EncoderConfig`] and an [`PixelShape`]:
//! observations are `[B, 3k, H, W]`, RGB frames stacked on channels **oldest
//! first**, raw values 0..=255 (the trunk scales by 1/255). See
//! `docs/encoders.md` for the layers, the ablations and the parameter counts.
#![warn(missing_docs)]

pub mod config;
pub mod encoder;
pub mod error;
pub mod head;
pub mod trunk;

pub use config::{EncoderConfig, PixelEncoderConfig, RLatteConfig, Variant};
pub use encoder::{param_count, Encoder, ParamCount};
pub use error::{EncoderError, Result};
pub use head::EncoderHead;
pub use trunk::{AttentionMaps, EncoderTrunk, PixelShape, PixelTrunk, RLatteTrunk, FRAME_CHANNELS};
