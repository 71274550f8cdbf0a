//! Behaviour tests of the encoders: shapes, configuration errors, σ = 0,
//! gradients reaching every parameter, finite-difference checks of the
//! attention trunk, actor/critic trunk tying and parameter counts.

use candle_core::{DType, Device, Tensor, Var};
use rlatte_encoder::{
    param_count, Encoder, EncoderConfig, EncoderError, PixelEncoderConfig, PixelShape,
    RLatteConfig, Variant,
};
use rlatte_nn::gradcheck::check_gradients;
use rlatte_nn::kernels::Compute;
use rlatte_nn::ParamGroup;

mod common;
use common::randn;

fn obs(b: usize, shape: PixelShape, dtype: DType) -> Tensor {
    // Deterministic pseudo-image with values in 0..=255.
    let n = b * shape.channels * shape.height * shape.width;
    let v: Vec<f32> = (0..n).map(|i| ((i * 7919 + 13) % 256) as f32).collect();
    Tensor::from_vec(
        v,
        (b, shape.channels, shape.height, shape.width),
        &Device::Cpu,
    )
    .unwrap()
    .to_dtype(dtype)
    .unwrap()
}

fn all_configs() -> Vec<EncoderConfig> {
    let mut v = vec![
        EncoderConfig::Pixel(PixelEncoderConfig::default()),
        EncoderConfig::Pixel(PixelEncoderConfig {
            num_filters: 64,
            ..Default::default()
        }),
    ];
    for variant in Variant::ALL {
        v.push(EncoderConfig::RLatte(RLatteConfig {
            variant,
            ..Default::default()
        }));
    }
    v
}

fn set_sigma(group: &ParamGroup, value: f64) {
    if let Some(s) = group.get("trunk.sigma") {
        let t = (s.ones_like().unwrap() * value).unwrap();
        s.set(&t).unwrap();
    }
}

#[test]
fn shapes_for_84_and_100_pixels() {
    for (px, side) in [(84usize, 35usize), (100, 43)] {
        let shape = PixelShape::frames(3, px, px);
        for cfg in all_configs() {
            let g = ParamGroup::new(0, &Device::Cpu);
            let enc = Encoder::new(&cfg, shape, Compute::F32, g.vb()).unwrap();
            let filters = match cfg {
                EncoderConfig::Pixel(c) => c.num_filters,
                EncoderConfig::RLatte(c) if c.variant == Variant::Concat => 2 * c.num_filters,
                EncoderConfig::RLatte(c) => c.num_filters,
            };
            assert_eq!(
                enc.trunk_dim(),
                filters * side * side,
                "{} at {px}",
                cfg.name()
            );
            assert_eq!(enc.feature_dim(), 50);
            let x = obs(2, shape, DType::U8);
            let t = enc.forward_trunk(&x).unwrap();
            assert_eq!(t.dims(), &[2, enc.trunk_dim()]);
            let y = enc.forward(&x).unwrap();
            assert_eq!(y.dims(), &[2, 50]);
            let yv = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            // RAD's head (the default): LayerNorm output, no tanh, so each
            // row has mean 0 and variance 1 (weight 1, bias 0 at init)
            for row in yv.chunks(50) {
                assert!(row.iter().all(|v| v.is_finite()));
                let mean = row.iter().sum::<f32>() / 50.0;
                let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 50.0;
                assert!(
                    mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-2,
                    "{mean} {var}"
                );
            }
            if let EncoderConfig::RLatte(_) = cfg {
                let m = enc.forward_maps(&x).unwrap();
                assert_eq!(m.x_f.dims(), &[2, 32, side, side]);
                assert_eq!(m.x_g.dims(), &[2, 32, side, side]);
                assert_eq!(m.attention.dims(), &[2, 32, side, side]);
                assert_eq!(m.x_hat_f.dims(), &[2, 32, side, side]);
                let sums = m
                    .attention
                    .sum((2, 3))
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-4));
            } else {
                assert!(matches!(
                    enc.forward_maps(&x),
                    Err(EncoderError::NoAttention(_))
                ));
            }
        }
    }
}

#[test]
fn bad_configs_name_the_field() {
    let g = ParamGroup::new(0, &Device::Cpu);
    let shape = PixelShape::frames(3, 84, 84);
    let field = |r: Result<Encoder, EncoderError>| match r {
        Err(EncoderError::InvalidConfig { field, .. }) => field,
        other => panic!("expected InvalidConfig, got {other:?}"),
    };
    let zero = EncoderConfig::Pixel(PixelEncoderConfig {
        num_filters: 0,
        ..Default::default()
    });
    assert_eq!(
        field(Encoder::new(&zero, shape, Compute::F32, g.vb())),
        "num_filters"
    );
    let zero = EncoderConfig::RLatte(RLatteConfig {
        frame_filters: 0,
        ..Default::default()
    });
    assert_eq!(
        field(Encoder::new(&zero, shape, Compute::F32, g.vb())),
        "frame_filters"
    );
    let zero = EncoderConfig::RLatte(RLatteConfig {
        num_layers: 0,
        ..Default::default()
    });
    assert_eq!(
        field(Encoder::new(&zero, shape, Compute::F32, g.vb())),
        "num_layers"
    );
    let zero = EncoderConfig::RLatte(RLatteConfig {
        feature_dim: 0,
        ..Default::default()
    });
    assert_eq!(
        field(Encoder::new(&zero, shape, Compute::F32, g.vb())),
        "feature_dim"
    );
    // Too small for the strides: 84 → 41 → ... needs at least 9 px for R-LAtte.
    for cfg in all_configs() {
        let r = Encoder::new(
            &cfg,
            PixelShape::frames(3, 8, 8),
            Compute::F32,
            g.vb().pp("small"),
        );
        assert_eq!(field(r), "obs_shape", "{}", cfg.name());
    }
    let e = Encoder::new(
        &EncoderConfig::default(),
        PixelShape::frames(3, 84, 5),
        Compute::F32,
        g.vb(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("too small"), "{e}");
    // Channels not a multiple of 3.
    let bad = PixelShape {
        channels: 8,
        height: 84,
        width: 84,
    };
    assert_eq!(
        field(Encoder::new(
            &EncoderConfig::default(),
            bad,
            Compute::F32,
            g.vb()
        )),
        "obs_shape.channels"
    );
    // A wrong observation at run time is an error, not a panic.
    let enc = Encoder::new(
        &EncoderConfig::default(),
        shape,
        Compute::F32,
        g.vb().pp("ok"),
    )
    .unwrap();
    let wrong = obs(2, PixelShape::frames(3, 100, 100), DType::F32);
    assert!(matches!(
        enc.forward(&wrong),
        Err(EncoderError::ObsShape { .. })
    ));
}

#[test]
fn sigma_zero_gives_exactly_the_x_f_output() {
    let shape = PixelShape::frames(3, 24, 24);
    let x = obs(2, shape, DType::F32);
    for variant in [
        Variant::Full,
        Variant::StackThenEncode,
        Variant::HadamardBefore,
        Variant::HadamardAfter,
    ] {
        let cfg = EncoderConfig::RLatte(RLatteConfig {
            variant,
            ..Default::default()
        });
        let g = ParamGroup::new(3, &Device::Cpu);
        let enc = Encoder::new(&cfg, shape, Compute::F32, g.vb()).unwrap();
        let m = enc.forward_maps(&x).unwrap();
        let d = (&m.x - &m.x_f)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0, "{variant}");
        // x̂_f itself is not zero, so σ really is what switches attention off.
        let xh = m
            .x_hat_f
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(xh > 0.0, "{variant}");
        let trunk = enc.forward_trunk(&x).unwrap();
        let flat_xf = m.x_f.flatten_from(1).unwrap();
        assert_eq!(
            (trunk - flat_xf)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
        // With σ ≠ 0 the output differs.
        set_sigma(&g, 0.5);
        let m = enc.forward_maps(&x).unwrap();
        let d = (&m.x - &m.x_f)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d > 0.0, "{variant}");
    }
}

/// σ starts at 0, and x = x_f + σ ⊙ x̂_f: at σ = 0 the gradients of q, v, h
/// (and of g, which only feeds the attention) are σ · (…) = 0 exactly, while
/// ∂L/∂σ is not. So the test first sets σ to a non-zero value; at init only σ
/// itself (and x_f's own path) would be non-zero — checked too.
#[test]
fn every_parameter_of_every_variant_gets_a_gradient() {
    let shape = PixelShape::frames(3, 24, 24);
    let x = obs(2, shape, DType::F32);
    for (i, cfg) in all_configs().into_iter().enumerate() {
        let g = ParamGroup::new(11, &Device::Cpu);
        let enc = Encoder::new(&cfg, shape, Compute::F32, g.vb()).unwrap();
        let r = randn(400 + i as u64, 0f32, 1.0, (2, 50), &Device::Cpu);
        let grad_norms = |g: &ParamGroup| {
            let loss = enc.forward(&x).unwrap().mul(&r).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            g.named_vars()
                .into_iter()
                .map(|(n, v)| {
                    let gn = grads
                        .get(v.as_tensor())
                        .map(|t| {
                            t.abs()
                                .unwrap()
                                .sum_all()
                                .unwrap()
                                .to_scalar::<f32>()
                                .unwrap()
                        })
                        .unwrap_or(0.0);
                    (n, gn)
                })
                .collect::<Vec<_>>()
        };
        if g.get("trunk.sigma").is_some() {
            for (n, gn) in grad_norms(&g) {
                let attention_only = ["trunk.q.", "trunk.v.", "trunk.h.", "trunk.g."]
                    .iter()
                    .any(|p| n.starts_with(p));
                if attention_only {
                    assert_eq!(
                        gn,
                        0.0,
                        "{}: {n} should have no gradient at σ = 0",
                        cfg.name()
                    );
                } else {
                    assert!(gn > 0.0, "{}: {n} has no gradient at σ = 0", cfg.name());
                }
            }
            set_sigma(&g, 0.5);
        }
        let norms = grad_norms(&g);
        assert!(norms.len() >= 4);
        for (n, gn) in norms {
            assert!(
                gn > 0.0 && gn.is_finite(),
                "{}: {n} has gradient {gn}",
                cfg.name()
            );
        }
    }
}

/// Finite differences (f64) of the whole trunk + head of every R-LAtte variant,
/// tiny sizes, with respect to every parameter (the attention block included).
#[test]
fn gradient_check_of_the_attention_trunks_f64() {
    let shape = PixelShape::frames(2, 11, 11); // p: 5×5, one stream layer: 3×3
    let x = obs(2, shape, DType::F64);
    for (vi, variant) in Variant::ALL.into_iter().enumerate() {
        let cfg = EncoderConfig::RLatte(RLatteConfig {
            frame_filters: 2,
            num_filters: 3,
            num_layers: 1,
            feature_dim: 4,
            tanh: true,
            variant,
        });
        let g = ParamGroup::with_dtype(5, DType::F64, &Device::Cpu);
        let enc = Encoder::new(&cfg, shape, Compute::F32, g.vb()).unwrap();
        // Move every parameter off its structured init (zero biases, zero σ,
        // zero off-centre taps) so every path is exercised.
        for (j, (_, v)) in g.named_vars().into_iter().enumerate() {
            let seed = 1000 + 100 * vi as u64 + j as u64;
            let noise = randn(seed, 0f64, 0.3, v.shape(), &Device::Cpu);
            v.set(&(v.as_tensor() + noise).unwrap()).unwrap();
        }
        let r = randn(500 + vi as u64, 0f64, 1.0, (2, 4), &Device::Cpu);
        let vars: Vec<Var> = g.vars();
        let rep = check_gradients(
            &vars,
            || {
                enc.forward(&x)
                    .map_err(candle_core::Error::wrap)?
                    .mul(&r)?
                    .sum_all()
            },
            1e-6,
            40,
        )
        .unwrap();
        assert!(rep.checked > 50, "{variant}: {rep:?}");
        assert!(rep.max_abs_grad > 1e-2, "{variant}: {rep:?}");
        assert!(rep.max_rel_err < 1e-5, "{variant}: {rep:?}");
    }
}

#[test]
fn actor_shares_the_critic_trunk_with_its_own_head() {
    let shape = PixelShape::frames(3, 24, 24);
    let cfg = EncoderConfig::default();
    let critic = ParamGroup::new(1, &Device::Cpu);
    let actor = ParamGroup::new(2, &Device::Cpu);
    let c_enc = Encoder::new(&cfg, shape, Compute::F32, critic.vb().pp("encoder")).unwrap();
    let a_enc =
        Encoder::with_shared_trunk(&cfg, c_enc.trunk().clone(), actor.vb().pp("encoder")).unwrap();
    assert!(
        actor.names().iter().all(|n| n.starts_with("encoder.head.")),
        "{:?}",
        actor.names()
    );
    assert!(critic
        .names()
        .iter()
        .any(|n| n.starts_with("encoder.trunk.")));
    let x = obs(2, shape, DType::F32);
    let before = a_enc
        .forward_trunk(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // Changing a critic trunk variable changes the actor's trunk output.
    let w = critic.get("encoder.trunk.f.0.bias").unwrap();
    w.set(&(w.ones_like().unwrap() * 0.3).unwrap()).unwrap();
    let after = a_enc
        .forward_trunk(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_ne!(before, after);
    // The detached view trains the actor head only.
    let grads = a_enc
        .forward_detached(&x)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for (n, v) in critic.named_vars() {
        assert!(
            grads.get(v.as_tensor()).is_none(),
            "{n} got a gradient through the detached view"
        );
    }
    assert!(actor
        .vars()
        .iter()
        .any(|v| grads.get(v.as_tensor()).is_some()));
}

#[test]
fn parameter_counts_match_the_architecture_by_hand() {
    let shape = PixelShape::frames(3, 84, 84);
    let head32 = 39_200 * 50 + 50 + 100;
    let p32 = param_count(&EncoderConfig::Pixel(PixelEncoderConfig::default()), shape).unwrap();
    assert_eq!(p32.trunk, (32 * 9 * 9 + 32) + 3 * (32 * 32 * 9 + 32));
    assert_eq!(p32.head, head32);
    let p64 = param_count(
        &EncoderConfig::Pixel(PixelEncoderConfig {
            num_filters: 64,
            ..Default::default()
        }),
        shape,
    )
    .unwrap();
    assert_eq!(
        p64.total(),
        (64 * 81 + 64) + 3 * (64 * 64 * 9 + 64) + 78_400 * 50 + 50 + 100
    );
    let full = param_count(&EncoderConfig::default(), shape).unwrap();
    let stream = (32 * 30 * 9 + 32) + 2 * (32 * 32 * 9 + 32);
    assert_eq!(
        full.trunk,
        (10 * 3 * 9 + 10) + 2 * stream + 3 * (32 * 32 + 32) + 32
    );
    assert_eq!(full.head, head32);
    let concat = param_count(
        &EncoderConfig::RLatte(RLatteConfig {
            variant: Variant::Concat,
            ..Default::default()
        }),
        shape,
    )
    .unwrap();
    assert_eq!(concat.trunk, full.trunk - 32);
    assert_eq!(concat.head, 78_400 * 50 + 50 + 100);
}

/// The training forward (`forward_trunk`, fused attention op) and the
/// picture forward (`forward_maps`, composed candle ops) give the same `x`
/// for every variant with attention switched on (σ = 0.5), and the same
/// parameter gradients.
#[test]
fn fused_training_forward_matches_the_composed_maps() {
    let shape = PixelShape {
        channels: 9,
        height: 24,
        width: 24,
    };
    let x = obs(2, shape, DType::F32);
    for (vi, variant) in [
        Variant::Full,
        Variant::StackThenEncode,
        Variant::HadamardBefore,
        Variant::HadamardAfter,
        Variant::Add,
        Variant::Concat,
    ]
    .into_iter()
    .enumerate()
    {
        let cfg = EncoderConfig::RLatte(RLatteConfig {
            variant,
            ..Default::default()
        });
        let g = ParamGroup::new(11, &Device::Cpu);
        let enc = Encoder::new(&cfg, shape, Compute::F32, g.vb()).unwrap();
        if !matches!(variant, Variant::Add | Variant::Concat) {
            set_sigma(&g, 0.5);
        }
        let fused = enc.forward_trunk(&x).unwrap();
        let composed = enc.forward_maps(&x).unwrap().x.flatten_from(1).unwrap();
        let scale = composed
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let d = (&fused - &composed)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        let d = d.to_scalar::<f32>().unwrap();
        assert!(d <= 1e-5 * scale.max(1.0), "{variant}: {d} (scale {scale})");
        // gradients of every parameter through both forwards
        let r = randn(600 + vi as u64, 0f32, 1.0, fused.shape(), &Device::Cpu);
        let gf = (&fused * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gc = (&composed * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (name, var) in g.named_vars() {
            let a = gf.get(var.as_tensor());
            let b = gc.get(var.as_tensor());
            match (a, b) {
                (Some(a), Some(b)) => {
                    let s = b
                        .abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    let e = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                    let e = e.to_scalar::<f32>().unwrap();
                    // (an absolute floor: softmax is shift invariant, so
                    // e.g. q's bias in hadamard-after has a zero gradient,
                    // ~1e-7 of rounding noise on both paths)
                    assert!(
                        e <= 1e-4 * s.max(1e-2),
                        "{variant}: gradient of {name}: {e} vs {s}"
                    );
                }
                (None, None) => {}
                _ => panic!("{variant}: gradient of {name} on one path only"),
            }
        }
    }
}

#[test]
fn the_compute_given_at_construction_reaches_every_op() {
    // The same parameters built three ways: fp32 on the fast kernels, on
    // im2col only and on candle's own ops give the same features and trunk
    // gradients, and each encoder reports the compute it was built with.
    use rlatte_nn::kernels::Kernels;
    let shape = PixelShape::frames(3, 48, 48);
    // random pixels in 1..=255: with RAD's delta-orthogonal init a pixel
    // black in every channel gives a pre-activation of exactly 0, where
    // candle's ReLU passes the gradient and ours does not (the documented
    // convention of `rlatte_nn::kernels::conv2d`)
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let px: Vec<u8> = (0..2 * shape.len())
        .map(|_| {
            // xorshift64: a fixed pseudo-random stream
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            1 + (state % 255) as u8
        })
        .collect();
    let x = Tensor::from_vec(px, (2, shape.channels, 48, 48), &Device::Cpu).unwrap();
    let mut bit_identical = 0;
    for cfg in all_configs() {
        let mut outs = Vec::new();
        for compute in [
            Compute::F32,
            Compute::F32.with_kernels(Kernels::Im2col),
            Compute::REFERENCE,
        ] {
            let g = ParamGroup::new(7, &Device::Cpu);
            let enc = Encoder::new(&cfg, shape, compute, g.vb()).unwrap();
            set_sigma(&g, 0.5);
            assert_eq!(enc.compute(), compute, "{}", cfg.name());
            assert_eq!(enc.trunk().compute(), compute, "{}", cfg.name());
            let y = enc.forward(&x).unwrap();
            // a fixed linear read-out (not Σy², which a LayerNorm output
            // keeps nearly constant, leaving only rounding in the gradient)
            let r: Vec<f32> = (0..y.elem_count())
                .map(|i| (i as f32 * 0.37).sin())
                .collect();
            let r = Tensor::from_vec(r, y.dims(), &Device::Cpu).unwrap();
            let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let mut named = g.named_vars();
            named.sort_by(|a, b| a.0.cmp(&b.0));
            let gw: Vec<Tensor> = named
                .iter()
                .filter(|(n, _)| n.starts_with("trunk."))
                .map(|(n, v)| {
                    grads
                        .get(v.as_tensor())
                        .unwrap_or_else(|| panic!("{}: no gradient for {n}", cfg.name()))
                        .clone()
                })
                .collect();
            outs.push((y, gw));
        }
        let rel = |a: &Tensor, b: &Tensor| {
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
            let m = b.abs().unwrap().max_all().unwrap();
            d.to_scalar::<f32>().unwrap() / m.to_scalar::<f32>().unwrap().max(1e-6)
        };
        for (i, (y, gw)) in outs.iter().enumerate().skip(1) {
            let e = rel(y, &outs[0].0);
            assert!(
                e < 1e-4,
                "{} compute #{i}: features rel err {e}",
                cfg.name()
            );
            // (the attention parameters' gradients are ~1e-3 of the others at
            // init, σ = 0.5, so their rounding reaches a few 1e-3 of their max)
            for (j, (a, b)) in gw.iter().zip(&outs[0].1).enumerate() {
                let e = rel(a, b);
                assert!(
                    e < 1e-2,
                    "{} compute #{i}: grad #{j} rel err {e}",
                    cfg.name()
                );
            }
        }
        if rel(&outs[2].0, &outs[0].0) == 0.0 {
            bit_identical += 1;
        }
    }
    // candle's ops really ran: their rounding differs from the fast kernels'
    assert!(
        bit_identical < all_configs().len(),
        "the reference features equal the fast ones bit for bit for every encoder"
    );
}
