//! Compares the encoders and the policy log-prob with the PyTorch reference of
//! `scripts/make_encoder_fixtures.py` on the same weights and inputs
//! (`tests/fixtures/torch_outputs.json`), at tolerance 1e-4.

mod common;

use std::collections::BTreeMap;

use rlatte_nn::SquashedGaussian;

const TOL: f32 = 1e-4;

fn fixtures() -> BTreeMap<String, serde_json::Value> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/torch_outputs.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn expected(f: &BTreeMap<String, serde_json::Value>, key: &str) -> Vec<f32> {
    f[key]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn encoders_match_pytorch() {
    let f = fixtures();
    let x = common::observation();
    for (name, cfg, seed) in common::cases() {
        let (group, enc) = common::build(&cfg, seed);
        let got = common::values(&enc.forward(&x).unwrap());
        let want = expected(&f, &name);
        assert_eq!(got.len(), common::BATCH * 50);
        let d = max_diff(&got, &want);
        assert!(d < TOL, "{name}: max |rust - torch| = {d}");
        // RAD's head (no tanh, the default) on the same weights: tanh of it is
        // the fixture.
        let rad = match cfg {
            rlatte_encoder::EncoderConfig::Pixel(c) => {
                rlatte_encoder::EncoderConfig::Pixel(rlatte_encoder::PixelEncoderConfig {
                    tanh: false,
                    ..c
                })
            }
            rlatte_encoder::EncoderConfig::RLatte(c) => {
                rlatte_encoder::EncoderConfig::RLatte(rlatte_encoder::RLatteConfig {
                    tanh: false,
                    ..c
                })
            }
        };
        let (_, rad_enc) = common::build(&rad, seed);
        let rad_out = common::values(&rad_enc.forward(&x).unwrap());
        assert!(
            rad_out.iter().any(|v| v.abs() > 1.0),
            "{name}: the RAD head has no tanh"
        );
        let squashed: Vec<f32> = rad_out.iter().map(|v| v.tanh()).collect();
        let d = max_diff(&squashed, &want);
        assert!(d < TOL, "{name} (RAD head): max |tanh(rust) - torch| = {d}");
        // The two samples differ, so the comparison is not of a constant.
        assert!(max_diff(&got[..50], &got[50..]) > 1e-2, "{name}");
        // The fixture is sensitive to the attention path: zeroing σ moves the output.
        if let Some(s) = group.get("trunk.sigma") {
            s.set(&s.zeros_like().unwrap()).unwrap();
            let off = common::values(&enc.forward(&x).unwrap());
            assert!(
                max_diff(&off, &want) > 1e-3,
                "{name}: attention barely matters"
            );
        }
    }
}

#[test]
fn policy_matches_pytorch() {
    let f = fixtures();
    let (mu, raw, eps) = common::policy_inputs();
    let d = SquashedGaussian::from_raw(mu, &raw).unwrap();
    let s = d.sample_with_noise(&eps).unwrap();
    for (key, t) in [
        ("policy.action", &s.action),
        ("policy.log_prob", &s.log_prob),
    ] {
        let dd = max_diff(&common::values(t), &expected(&f, key));
        assert!(dd < TOL, "{key}: {dd}");
    }
    let dd = max_diff(
        &common::values(&d.mode().unwrap()),
        &expected(&f, "policy.mode"),
    );
    assert!(dd < TOL);
}
