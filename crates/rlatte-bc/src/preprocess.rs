//! Bringing dataset frames to the encoder input: the shape check, RAD's random
//! crop (one offset per sample, training) and the centre crop (validation and
//! environment evaluation), on u8 batches `[B, C, H, W]`.

use rand::Rng;

use crate::config::Augmentation;
use crate::dataset::ObsShape;
use crate::error::{BcError, Result};

/// Check that dataset observations of shape `data` can feed an encoder taking
/// `input` with augmentation `aug`: same channels, frames at least as large,
/// and strictly larger frames when random crop is asked for.
pub fn check_shapes(data: ObsShape, input: ObsShape, aug: Augmentation) -> Result<()> {
    let err = |hint| BcError::ObservationShape {
        data_channels: data.channels,
        data_height: data.height,
        data_width: data.width,
        enc_channels: input.channels,
        enc_height: input.height,
        enc_width: input.width,
        hint,
    };
    if data.channels != input.channels {
        return Err(err(
            "the channel counts (3 × stacked frames) must match: check frame_stack",
        ));
    }
    if data.height < input.height || data.width < input.width {
        return Err(err(
            "frames smaller than the encoder input: collect at a larger render size",
        ));
    }
    if aug == Augmentation::Crop && (data.height == input.height && data.width == input.width) {
        return Err(err(
            "random crop needs frames larger than the encoder input (RAD: 100 → 84); \
             collect at a larger render size or use augmentation none",
        ));
    }
    Ok(())
}

/// Top-left corner of the centre crop of `input` out of `data`.
pub fn centre_offset(data: ObsShape, input: ObsShape) -> (usize, usize) {
    (
        (data.height - input.height) / 2,
        (data.width - input.width) / 2,
    )
}

/// A uniformly random top-left corner (inclusive range, as RAD's `random_crop`).
pub fn random_offset<R: Rng + ?Sized>(
    data: ObsShape,
    input: ObsShape,
    rng: &mut R,
) -> (usize, usize) {
    (
        rng.gen_range(0..=data.height - input.height),
        rng.gen_range(0..=data.width - input.width),
    )
}

/// Crop each observation of `src` (`offsets.len()` observations of shape
/// `data`, concatenated) at its own offset to shape `input`, appending to `dst`.
/// Shapes must have passed [`check_shapes`]; offsets must keep the crop inside.
pub fn crop_batch(
    src: &[u8],
    data: ObsShape,
    input: ObsShape,
    offsets: &[(usize, usize)],
    dst: &mut Vec<u8>,
) -> Result<()> {
    if src.len() != offsets.len() * data.len() {
        return Err(BcError::Dataset(format!(
            "batch holds {} bytes, expected {} observations of {} bytes",
            src.len(),
            offsets.len(),
            data.len()
        )));
    }
    dst.reserve(offsets.len() * input.len());
    for (obs, &(top, left)) in src.chunks_exact(data.len()).zip(offsets) {
        if top + input.height > data.height || left + input.width > data.width {
            return Err(BcError::Dataset(format!(
                "crop offset ({top}, {left}) leaves the {}×{} frame",
                data.height, data.width
            )));
        }
        for c in 0..data.channels {
            let plane = &obs[c * data.height * data.width..(c + 1) * data.height * data.width];
            for y in top..top + input.height {
                let row = y * data.width;
                dst.extend_from_slice(&plane[row + left..row + left + input.width]);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const D: ObsShape = ObsShape {
        channels: 2,
        height: 4,
        width: 5,
    };
    const I: ObsShape = ObsShape {
        channels: 2,
        height: 2,
        width: 3,
    };

    #[test]
    fn crops_pick_the_right_pixels() {
        // pixel value = 100·c + 10·y + x
        let src: Vec<u8> = (0..2)
            .flat_map(|c| {
                (0..4).flat_map(move |y| (0..5).map(move |x| (100 * c + 10 * y + x) as u8))
            })
            .collect();
        let mut dst = Vec::new();
        crop_batch(&src, D, I, &[centre_offset(D, I)], &mut dst).unwrap();
        assert_eq!(centre_offset(D, I), (1, 1));
        assert_eq!(dst, [11, 12, 13, 21, 22, 23, 111, 112, 113, 121, 122, 123]);
        let two: Vec<u8> = src.iter().chain(src.iter()).copied().collect();
        dst.clear();
        crop_batch(&two, D, I, &[(0, 0), (2, 2)], &mut dst).unwrap();
        assert_eq!(&dst[..3], &[0, 1, 2]);
        assert_eq!(&dst[12..15], &[22, 23, 24]);
        assert!(crop_batch(&src, D, I, &[(3, 0)], &mut dst).is_err());
    }

    #[test]
    fn random_offsets_cover_the_range() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..500 {
            seen.insert(random_offset(D, I, &mut rng));
        }
        assert_eq!(seen.len(), 3 * 3);
    }

    #[test]
    fn shape_errors_say_what_to_do() {
        let e = check_shapes(D, ObsShape { channels: 9, ..I }, Augmentation::None).unwrap_err();
        assert!(e.to_string().contains("frame_stack"), "{e}");
        let e = check_shapes(I, D, Augmentation::None).unwrap_err();
        assert!(e.to_string().contains("smaller"), "{e}");
        let e = check_shapes(D, D, Augmentation::Crop).unwrap_err();
        assert!(e.to_string().contains("random crop"), "{e}");
        check_shapes(D, D, Augmentation::None).unwrap();
        check_shapes(D, I, Augmentation::Crop).unwrap();
    }
}
