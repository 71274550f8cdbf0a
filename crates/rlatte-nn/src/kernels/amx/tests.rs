//! The AMX kernels against f64 references (stride 1 and 2, encoder and odd
//! shapes, u8 inputs) and the fp32 fallback where the unit or the geometry is missing.

use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// f64 reference forward: `relu?(conv(x, w) + b)` (no padding).
fn ref_forward(g: &ConvGeom, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f64> {
    let (k, t_n) = (g.k, g.k * g.k);
    let mut y = vec![0.0f64; g.batch * g.out_len()];
    for n in 0..g.batch {
        for o in 0..g.c_out {
            for oy in 0..g.oh {
                for ox in 0..g.ow {
                    let mut s = b[o] as f64;
                    for c in 0..g.c_in {
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                let xv = x[((n * g.c_in + c) * g.h + iy) * g.w + ix];
                                let wv = w[(o * g.c_in + c) * t_n + ky * k + kx];
                                s += xv as f64 * wv as f64;
                            }
                        }
                    }
                    if relu {
                        s = s.max(0.0);
                    }
                    y[((n * g.c_out + o) * g.oh + oy) * g.ow + ox] = s;
                }
            }
        }
    }
    y
}

/// f64 reference gradients `(dx, dw, db)`, the ReLU mask taken from `y`.
#[allow(clippy::needless_range_loop)] // index arithmetic mirrors the maths
fn ref_backward(
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (k, t_n) = (g.k, g.k * g.k);
    let mut dx = vec![0.0f64; g.batch * g.in_len()];
    let mut dw = vec![0.0f64; g.c_out * g.c_in * t_n];
    let mut db = vec![0.0f64; g.c_out];
    for n in 0..g.batch {
        for o in 0..g.c_out {
            for oy in 0..g.oh {
                for ox in 0..g.ow {
                    let i = ((n * g.c_out + o) * g.oh + oy) * g.ow + ox;
                    let gv = if relu && y[i] <= 0.0 {
                        0.0
                    } else {
                        dy[i] as f64
                    };
                    db[o] += gv;
                    for c in 0..g.c_in {
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                let xi = ((n * g.c_in + c) * g.h + iy) * g.w + ix;
                                let wi = (o * g.c_in + c) * t_n + ky * k + kx;
                                dx[xi] += gv * w[wi] as f64;
                                dw[wi] += gv * x[xi] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    (dx, dw, db)
}

/// Relative max-norm error `max|a − r| / max|r|`.
fn rel_err(a: &[f32], r: &[f64]) -> f64 {
    assert_eq!(a.len(), r.len());
    let scale = r.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-30);
    let diff = a
        .iter()
        .zip(r)
        .fold(0.0f64, |m, (&a, &r)| m.max((a as f64 - r).abs()));
    diff / scale
}

use crate::test_util::uniform_vec as random;

/// Checks forward and all three gradients of one stride-1 shape against
/// the f64 reference (see [`check_strided`]).
fn check(batch: usize, c_in: usize, h: usize, w: usize, c_out: usize, k: usize, relu: bool) {
    check_strided(batch, c_in, h, w, c_out, k, 1, relu);
}

/// Checks forward and all three gradients of one shape against the f64
/// reference: within bf16 tolerance, and not within fp32 rounding (so the
/// bf16 tile path really ran). Stride 2 has no input gradient on the
/// tiles: its dx is the fp32 path's, within fp32 tolerance.
#[allow(clippy::too_many_arguments)]
fn check_strided(
    batch: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    relu: bool,
) {
    let g = ConvGeom::new(batch, c_in, h, w, c_out, k, stride, 0).expect("valid geometry");
    let seed = (batch * 1_000_003 + c_in * 1009 + h * 101 + w * 7 + c_out * 3 + k) as u64
        + 17 * stride as u64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed + relu as u64);
    let x = random(&mut rng, batch * g.in_len());
    let wt = random(&mut rng, c_out * c_in * k * k);
    let b = random(&mut rng, c_out);
    let dy = random(&mut rng, batch * g.out_len());
    let shape = format!("b{batch} {c_in}→{c_out} k{k} s{stride} {h}×{w} relu={relu}");

    let y_ref = ref_forward(&g, &x, &wt, &b, relu);
    let y = forward(&g, &x, &wt, &b, relu);
    let e_y = rel_err(&y, &y_ref);
    assert!(e_y <= 2e-2, "forward {shape}: rel err {e_y}");

    // the mask comes from the reference output, the same for both sides
    let y32: Vec<f32> = y_ref.iter().map(|&v| v as f32).collect();
    let (dx_ref, dw_ref, db_ref) = ref_backward(&g, &x, &wt, &y32, &dy, relu);
    let need = GradMask {
        dx: true,
        dw: true,
        db: true,
    };
    let grads = backward(&g, &x, &wt, &y32, &dy, relu, need);
    let dx = grads.dx.expect("dx requested");
    let dw = grads.dw.expect("dw requested");
    let db = grads.db.expect("db requested");
    let (e_dx, e_dw, e_db) = (
        rel_err(&dx, &dx_ref),
        rel_err(&dw, &dw_ref),
        rel_err(&db, &db_ref),
    );
    if !available() {
        // No AMX on this CPU/OS: the fp32 kernels run instead, exactly
        // as `conv_cpu` computes, and at fp32 accuracy.
        assert_eq!(
            y,
            super::super::conv_cpu::forward(super::super::isa::vector_isa(), &g, &x, &wt, &b, relu),
            "{shape}"
        );
        let f = super::super::conv_cpu::backward(
            super::super::isa::vector_isa(),
            &g,
            &x,
            &wt,
            &y32,
            &dy,
            relu,
            need,
        );
        assert_eq!(f.dx.as_deref(), Some(dx.as_slice()), "dx {shape}");
        assert_eq!(f.dw.as_deref(), Some(dw.as_slice()), "dw {shape}");
        assert_eq!(f.db.as_deref(), Some(db.as_slice()), "db {shape}");
        for (name, e) in [("forward", e_y), ("dx", e_dx), ("dw", e_dw), ("db", e_db)] {
            assert!(e <= 1e-4, "fp32 fallback {name} {shape}: rel err {e}");
        }
        return;
    }
    let dx_tol = if stride == 1 { 2e-2 } else { 1e-4 };
    assert!(e_dx <= dx_tol, "dx {shape}: rel err {e_dx}");
    assert!(e_dw <= 2e-2, "dw {shape}: rel err {e_dw}");
    // the bias gradient is an fp32 sum
    assert!(e_db <= 1e-4, "db {shape}: rel err {e_db}");
    // bf16 products: well above fp32 rounding (~1e-7)
    let mut bf16_results = vec![("forward", e_y), ("dw", e_dw)];
    if stride == 1 {
        bf16_results.push(("dx", e_dx));
    }
    for (name, e) in bf16_results {
        assert!(e > 1e-5, "{name} {shape}: rel err {e} too small for bf16");
    }

    // only some gradients: the others are None, the requested ones agree
    let part = backward(
        &g,
        &x,
        &wt,
        &y32,
        &dy,
        relu,
        GradMask {
            dx: false,
            dw: true,
            db: false,
        },
    );
    assert!(part.dx.is_none() && part.db.is_none());
    assert_eq!(part.dw.as_deref(), Some(dw.as_slice()), "dw alone {shape}");
    let part = backward(
        &g,
        &x,
        &wt,
        &y32,
        &dy,
        relu,
        GradMask {
            dx: true,
            dw: false,
            db: false,
        },
    );
    assert!(part.dw.is_none() && part.db.is_none());
    assert_eq!(part.dx.as_deref(), Some(dx.as_slice()), "dx alone {shape}");
}

#[test]
fn available_is_stable_and_does_not_panic() {
    let a = available();
    assert_eq!(a, available());
}

#[test]
fn bf16_rounds_to_nearest_even() {
    assert_eq!(bf16(1.0), 0x3f80);
    // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0)
    assert_eq!(bf16(f32::from_bits(0x3f80_8000)), 0x3f80);
    // just above halfway rounds up
    assert_eq!(bf16(f32::from_bits(0x3f80_8001)), 0x3f81);
    // halfway from an odd mantissa rounds up to even
    assert_eq!(bf16(f32::from_bits(0x3f81_8000)), 0x3f82);
    assert_eq!(bf16(-2.0), 0xc000);
    assert_eq!(bf16(f32::INFINITY), 0x7f80);
    assert!(f32::from_bits((bf16(f32::NAN) as u32) << 16).is_nan());
}

// Where AMX is missing, `check` asserts the fp32 fallback instead of the
// bf16 tolerances (see `check_strided`).
#[test]
fn matches_reference_on_encoder_shapes() {
    check(3, 30, 41, 41, 32, 3, true);
    check(3, 32, 41, 41, 32, 3, true);
    check(3, 32, 35, 35, 32, 1, false);
}

#[test]
fn matches_reference_on_odd_shapes() {
    check(1, 3, 9, 11, 10, 3, true);
    check(2, 10, 7, 6, 17, 3, false);
    check(1, 17, 5, 5, 3, 2, true);
    check(2, 33, 8, 9, 40, 3, false);
    check(1, 4, 12, 10, 6, 5, true);
    check(3, 5, 3, 3, 7, 3, false); // one output position
    check(1, 64, 6, 7, 48, 1, true);
}

#[test]
fn matches_reference_with_stride_2() {
    // the encoders' first layers: 9 stacked channels, 3 per frame
    check_strided(3, 9, 84, 84, 32, 3, 2, true);
    check_strided(2, 3, 84, 84, 32, 3, 2, true);
    // odd sizes (uneven phases), odd channels, other kernels
    check_strided(2, 5, 11, 9, 17, 3, 2, false);
    check_strided(1, 2, 10, 13, 33, 2, 2, true);
    check_strided(2, 4, 15, 14, 16, 5, 2, true);
    check_strided(1, 12, 3, 3, 20, 3, 2, false); // one output position
}

#[test]
fn narrow_stride_2_layers_run_fp32() {
    // fewer than S2_MIN_OUT outputs (R-LAtte's per-frame 3 → 10): the
    // fp32 direct kernels, bit for bit, for f32 and u8 inputs
    let g = ConvGeom::new(2, 3, 20, 20, 10, 3, 2, 0).expect("valid geometry");
    assert!(!supports(&g));
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let px: Vec<u8> = (0..2 * g.in_len()).map(|_| rng.gen()).collect();
    let xf: Vec<f32> = px.iter().map(|&v| v as f32).collect();
    let w = random(&mut rng, 10 * 3 * 9);
    let b = random(&mut rng, 10);
    let y = forward(&g, &xf, &w, &b, true);
    assert_eq!(
        y,
        super::super::conv_cpu::forward(super::super::isa::vector_isa(), &g, &xf, &w, &b, true)
    );
    assert_eq!(forward(&g, &px, &w, &b, true), y);
}

#[test]
fn stride_2_reads_u8_pixels_as_their_f32_values() {
    let g = ConvGeom::new(3, 9, 20, 17, 32, 3, 2, 0).expect("valid geometry");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let px: Vec<u8> = (0..3 * g.in_len()).map(|_| rng.gen()).collect();
    let xf: Vec<f32> = px.iter().map(|&v| v as f32).collect();
    let w: Vec<f32> = random(&mut rng, 32 * 9 * 9)
        .iter()
        .map(|v| v / 255.0)
        .collect();
    let b = random(&mut rng, 32);
    let y = forward(&g, &px, &w, &b, true);
    assert_eq!(y, forward(&g, &xf, &w, &b, true));
    let e = rel_err(&y, &ref_forward(&g, &xf, &w, &b, true));
    if available() {
        assert!(e <= 2e-2 && e > 1e-5, "u8 forward rel err {e}");
    } else {
        // the fp32 fallback
        assert!(e <= 1e-4, "u8 forward (fp32 fallback) rel err {e}");
    }
    let dy = random(&mut rng, 3 * g.out_len());
    let need = GradMask {
        dx: false,
        dw: true,
        db: true,
    };
    let from_u8 = backward(&g, &px, &w, &y, &dy, true, need);
    let from_f32 = backward(&g, &xf, &w, &y, &dy, true, need);
    assert!(from_u8.dx.is_none());
    assert_eq!(from_u8.dw, from_f32.dw);
    assert_eq!(from_u8.db, from_f32.db);
}

#[test]
fn other_geometries_fall_back_to_fp32() {
    // padding: not an AMX geometry, so the fp32 path runs (exact-ish)
    let g = ConvGeom::new(2, 3, 9, 9, 4, 3, 2, 1).expect("valid geometry");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let x = random(&mut rng, 2 * g.in_len());
    let w = random(&mut rng, 4 * 3 * 9);
    let b = random(&mut rng, 4);
    let y = forward(&g, &x, &w, &b, false);
    let y_ref =
        super::super::conv_cpu::forward(super::super::isa::vector_isa(), &g, &x, &w, &b, false);
    assert_eq!(y, y_ref);
}
