//! Image operations on channels-first u8 frames (`[c, h, w]`, row-major): area resize (e.g.
//! 100 → 84) and crops (centre or at any offset). Free functions, for the agent side.
//!
//! Area resize averages every source pixel an output pixel covers, weighted by the covered
//! fraction (OpenCV's `INTER_AREA` for down-scaling), then rounds to the nearest integer.

use crate::error::EnvError;

/// Checks that `src` holds `c * h * w` bytes.
fn check_len(what: &str, src: &[u8], c: usize, h: usize, w: usize) -> Result<(), EnvError> {
    if src.len() != c * h * w {
        return Err(EnvError::InvalidArgument(format!(
            "{what}: image has {} bytes, shape [{c}, {h}, {w}] needs {}",
            src.len(),
            c * h * w
        )));
    }
    Ok(())
}

/// For each of `n_out` output cells over `n_in` input cells: the input cells it covers and the
/// fraction of the output cell each one fills (the fractions of one output sum to 1).
fn area_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let (start, end) = (o as f64 * scale, (o + 1) as f64 * scale);
            let first = start.floor() as usize;
            let last = (end.ceil() as usize).min(n_in);
            (first..last)
                .filter_map(|i| {
                    let overlap = (end.min((i + 1) as f64) - start.max(i as f64)).max(0.0);
                    (overlap > 1e-12).then_some((i, (overlap / scale) as f32))
                })
                .collect()
        })
        .collect()
}

/// Resizes a `[c, h, w]` u8 image to `[c, out_h, out_w]` by area averaging.
///
/// Meant for down-scaling (100 → 84); up-scaling works too (each output pixel then takes the
/// one or two source pixels under it).
pub fn area_resize(
    src: &[u8],
    c: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<u8>, EnvError> {
    check_len("area_resize", src, c, h, w)?;
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        return Err(EnvError::InvalidArgument(format!(
            "area_resize: sizes must be positive, got {h}x{w} -> {out_h}x{out_w}"
        )));
    }
    let wx = area_weights(w, out_w);
    let wy = area_weights(h, out_h);
    let mut out = vec![0u8; c * out_h * out_w];
    let mut rows = vec![0f32; h * out_w];
    for ch in 0..c {
        let plane = &src[ch * h * w..(ch + 1) * h * w];
        // Horizontal pass: every source row to out_w columns.
        for y in 0..h {
            let row = &plane[y * w..(y + 1) * w];
            for (x, taps) in wx.iter().enumerate() {
                rows[y * out_w + x] = taps.iter().map(|&(i, f)| row[i] as f32 * f).sum();
            }
        }
        // Vertical pass.
        let dst = &mut out[ch * out_h * out_w..(ch + 1) * out_h * out_w];
        for (y, taps) in wy.iter().enumerate() {
            for x in 0..out_w {
                let v: f32 = taps.iter().map(|&(i, f)| rows[i * out_w + x] * f).sum();
                dst[y * out_w + x] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    Ok(out)
}

/// Crops `[c, h, w]` to `[c, out_h, out_w]` starting at row `top`, column `left`.
#[allow(clippy::too_many_arguments)]
pub fn crop(
    src: &[u8],
    c: usize,
    h: usize,
    w: usize,
    top: usize,
    left: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<u8>, EnvError> {
    check_len("crop", src, c, h, w)?;
    if top + out_h > h || left + out_w > w {
        return Err(EnvError::InvalidArgument(format!(
            "crop: window {out_h}x{out_w} at ({top}, {left}) leaves the {h}x{w} image"
        )));
    }
    let mut out = Vec::with_capacity(c * out_h * out_w);
    for ch in 0..c {
        for y in top..top + out_h {
            let start = ch * h * w + y * w + left;
            out.extend_from_slice(&src[start..start + out_w]);
        }
    }
    Ok(out)
}

/// Crops the centre `[c, out_h, out_w]` window of `[c, h, w]` (offsets `(h - out_h) / 2`,
/// `(w - out_w) / 2`, rounded down).
pub fn center_crop(
    src: &[u8],
    c: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<u8>, EnvError> {
    if out_h > h || out_w > w {
        return Err(EnvError::InvalidArgument(format!(
            "center_crop: window {out_h}x{out_w} is larger than the {h}x{w} image"
        )));
    }
    crop(src, c, h, w, (h - out_h) / 2, (w - out_w) / 2, out_h, out_w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one() {
        for (n_in, n_out) in [(100, 84), (10, 3), (7, 7), (3, 5)] {
            for taps in area_weights(n_in, n_out) {
                let s: f32 = taps.iter().map(|t| t.1).sum();
                assert!((s - 1.0).abs() < 1e-5, "{n_in}->{n_out}: {s}");
            }
        }
    }
}
