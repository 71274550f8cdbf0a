//! Area resize and crops on channels-first u8 images, against hand-computed values.

use rlatte_envs::wrappers::image_ops::{area_resize, center_crop, crop};

#[test]
fn area_resize_halves_by_averaging_blocks() {
    // One channel 2x4 -> 1x2: each output averages a 2x2 block.
    let src = [0, 10, 100, 200, 20, 30, 50, 51];
    let out = area_resize(&src, 1, 2, 4, 1, 2).unwrap();
    assert_eq!(out, vec![15, 100]); // (0+10+20+30)/4 = 15, (100+200+50+51)/4 = 100.25
}

#[test]
fn area_resize_100_to_84_keeps_constants_and_mean() {
    let c = 3;
    let flat = vec![77u8; c * 100 * 100];
    let out = area_resize(&flat, c, 100, 100, 84, 84).unwrap();
    assert_eq!(out.len(), c * 84 * 84);
    assert!(out.iter().all(|&v| v == 77));
    // A ramp: the mean is preserved up to rounding, channels stay apart.
    let mut ramp = vec![0u8; c * 100 * 100];
    for ch in 0..c {
        for y in 0..100 {
            for x in 0..100 {
                ramp[ch * 10000 + y * 100 + x] = (x * 2 + ch * 10) as u8;
            }
        }
    }
    let out = area_resize(&ramp, c, 100, 100, 84, 84).unwrap();
    for ch in 0..c {
        let mean_in: f64 = ramp[ch * 10000..(ch + 1) * 10000]
            .iter()
            .map(|&v| v as f64)
            .sum::<f64>()
            / 10000.0;
        let plane = &out[ch * 84 * 84..(ch + 1) * 84 * 84];
        let mean_out: f64 = plane.iter().map(|&v| v as f64).sum::<f64>() / (84.0 * 84.0);
        assert!(
            (mean_in - mean_out).abs() < 0.5,
            "channel {ch}: {mean_in} vs {mean_out}"
        );
        // First output column covers source columns 0..1.19: (0*1 + 2*0.19)/1.19 ≈ 0.32 -> 0.
        assert_eq!(plane[0], (ch * 10) as u8);
        // Monotone along x.
        assert!(plane[..84].windows(2).all(|w| w[0] <= w[1]));
    }
}

#[test]
fn crops_pick_the_right_window() {
    // 2 channels of 3x4, value = 100*c + 10*y + x.
    let mut src = vec![0u8; 2 * 12];
    for c in 0..2 {
        for y in 0..3 {
            for x in 0..4 {
                src[c * 12 + y * 4 + x] = (100 * c + 10 * y + x) as u8;
            }
        }
    }
    let out = crop(&src, 2, 3, 4, 1, 2, 2, 2).unwrap();
    assert_eq!(out, vec![12, 13, 22, 23, 112, 113, 122, 123]);
    let out = center_crop(&src, 2, 3, 4, 1, 2).unwrap();
    assert_eq!(out, vec![11, 12, 111, 112]);
}

#[test]
fn bad_shapes_are_errors() {
    let src = vec![0u8; 12];
    assert!(area_resize(&src, 3, 2, 3, 1, 1).is_err()); // 18 bytes expected
    assert!(area_resize(&src, 3, 2, 2, 0, 1).is_err());
    assert!(crop(&src, 3, 2, 2, 1, 0, 2, 2).is_err());
    assert!(center_crop(&src, 3, 2, 2, 3, 1).is_err());
}
