//! `rlatte params`: parameter counts of the pixel encoder and of R-LAtte with
//! each variant (trunk = convs and σ, head = Linear + LayerNorm), for stacked
//! frames of the given size.

use anyhow::{bail, Result};
use rlatte_encoder::{param_count, EncoderConfig, PixelShape, PixelEncoderConfig, RLatteConfig, Variant};

/// Arguments of `rlatte params`.
#[derive(Debug, clap::Args)]
pub struct ParamsArgs {
    /// Side of the frames the encoder sees.
    #[arg(long, default_value_t = 84)]
    image_size: usize,
    /// Frames stacked per observation.
    #[arg(long, default_value_t = 3)]
    frames: usize,
}

/// The encoders the table lists: pixel (32 and 64 filters), then R-LAtte with every variant.
pub fn encoders() -> Vec<(String, EncoderConfig)> {
    let mut out = vec![
        ("pixel".to_string(), EncoderConfig::Pixel(PixelEncoderConfig::default())),
        (
            "pixel-64".to_string(),
            EncoderConfig::Pixel(PixelEncoderConfig {
                num_filters: 64,
                ..PixelEncoderConfig::default()
            }),
        ),
    ];
    for v in Variant::ALL {
        let name = if v == Variant::Full { "rlatte".to_string() } else { format!("rlatte-{v}") };
        out.push((
            name,
            EncoderConfig::RLatte(RLatteConfig {
                variant: v,
                ..RLatteConfig::default()
            }),
        ));
    }
    out
}

/// Run the command.
pub fn run(args: &ParamsArgs) -> Result<()> {
    if args.image_size == 0 || args.frames == 0 {
        bail!("--image-size and --frames must be at least 1");
    }
    let obs = PixelShape::frames(args.frames, args.image_size, args.image_size);
    println!(
        "encoder parameters for {} stacked {}x{} frames",
        args.frames, args.image_size, args.image_size
    );
    println!("{:<28} {:>12} {:>12} {:>12}", "encoder", "trunk", "head", "total");
    for (name, cfg) in encoders() {
        let c = param_count(&cfg, obs)?;
        println!("{:<28} {:>12} {:>12} {:>12}", name, c.trunk, c.head, c.total());
    }
    Ok(())
}
