//! Prints the parameter counts of every encoder at 84×84 with 3 frames (the
//! table of docs/encoders.md):
//! `cargo run -p rlatte-encoder --example param_counts`.

use rlatte_encoder::{
    param_count, EncoderConfig, PixelEncoderConfig, PixelShape, RLatteConfig, Variant,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let shape = PixelShape::frames(3, 84, 84);
    let mut rows = vec![
        (
            "pixel (RAD, 32 filters)".to_string(),
            EncoderConfig::Pixel(PixelEncoderConfig::default()),
        ),
        (
            "pixel (RAD, 64 filters)".to_string(),
            EncoderConfig::Pixel(PixelEncoderConfig {
                num_filters: 64,
                ..Default::default()
            }),
        ),
    ];
    for variant in Variant::ALL {
        rows.push((
            format!("rlatte {variant}"),
            EncoderConfig::RLatte(RLatteConfig {
                variant,
                ..Default::default()
            }),
        ));
    }
    println!("| encoder | trunk (convs, σ) | head (fc, LayerNorm) | total |");
    println!("| --- | ---: | ---: | ---: |");
    for (name, cfg) in rows {
        let c = param_count(&cfg, shape)?;
        println!("| {name} | {} | {} | {} |", c.trunk, c.head, c.total());
    }
    Ok(())
}
