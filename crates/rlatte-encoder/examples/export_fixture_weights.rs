//! Writes the weights of the fixture encoders (see `tests/common/mod.rs`) as
//! safetensors files into a folder, for `scripts/make_encoder_fixtures.py` to
//! load into its PyTorch implementation. Also writes this implementation's
//! outputs (`rust_outputs.json`) so the script can print the differences.
//!
//! `cargo run -p rlatte-encoder --example export_fixture_weights -- /tmp/rlatte-fixture-weights`

#[path = "../tests/common/mod.rs"]
mod common;

use std::collections::BTreeMap;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "/tmp/rlatte-fixture-weights".to_string());
    std::fs::create_dir_all(&dir)?;
    let x = common::observation();
    let mut outputs = BTreeMap::new();
    for (name, cfg, seed) in common::cases() {
        let (group, enc) = common::build(&cfg, seed);
        group.save(format!("{dir}/{name}.safetensors"))?;
        let feats = enc.forward(&x)?;
        outputs.insert(name.clone(), common::values(&feats));
        println!("{name}: {} parameters", group.num_params());
    }
    let (mu, raw, eps) = common::policy_inputs();
    let d = rlatte_nn::SquashedGaussian::from_raw(mu, &raw)?;
    let s = d.sample_with_noise(&eps)?;
    outputs.insert("policy.action".into(), common::values(&s.action));
    outputs.insert("policy.log_prob".into(), common::values(&s.log_prob));
    outputs.insert("policy.mode".into(), common::values(&d.mode()?));
    std::fs::write(
        format!("{dir}/rust_outputs.json"),
        serde_json::to_string(&outputs)?,
    )?;
    println!("wrote {dir}");
    Ok(())
}
