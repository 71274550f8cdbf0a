//! Bringing dataset frames to the encoder input, on u8 batches `[B, C, H, W]`:
//! the behaviour-cloning shape check ([`check_shapes`]) and the two crops,
//! which are rlatte-sac's augmentation (`rlatte_sac::augment`):
//! [`random_crop`] is RAD's random crop (`Augmentation::Crop { size }` →
//! `apply_train`, one offset per sample drawn from the caller's RNG, training)
//! and [`centre_crop`] its centre crop (`apply_eval`, validation and the
//! environment evaluation). Frames already at the encoder size pass through
//! unchanged (rlatte-sac's `Augmentation::None`).
//!
//! rlatte-sac crops square `size`×`size` windows, so an encoder input smaller
//! than the dataset frames must be square ([`check_shapes`] says so); the
//! frames themselves may be any height × width.

use rand::Rng;
use rlatte_sac::augment::{Augmentation as SacAugmentation, BatchShape};

use crate::dataset::{obs_len, PixelShape};
use crate::error::{BcError, Result};
use rlatte_sac::AugmentationKind;

/// Check that dataset observations of shape `data` can feed an encoder taking
/// `input` with augmentation `aug`: same channels, frames at least as large,
/// a square input when frames must be cropped, and strictly larger frames
/// when random crop is asked for.
pub fn check_shapes(data: PixelShape, input: PixelShape, aug: AugmentationKind) -> Result<()> {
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
    let same_size = data.height == input.height && data.width == input.width;
    if !same_size && input.height != input.width {
        return Err(err(
            "frames larger than the encoder input are cropped to a square (rlatte-sac's \
             crop): use a square encoder input",
        ));
    }
    if aug == AugmentationKind::Crop && same_size {
        return Err(err(
            "random crop needs frames larger than the encoder input (RAD: 100 → 84); \
             collect at a larger render size or use augmentation none",
        ));
    }
    Ok(())
}

/// The rlatte-sac augmentation taking a batch of `src` (observations of shape
/// `data`, concatenated) to `input`, and the batch's shape.
fn sac_crop(
    src: &[u8],
    data: PixelShape,
    input: PixelShape,
) -> Result<(SacAugmentation, BatchShape)> {
    check_shapes(data, input, AugmentationKind::None)?;
    let obs = obs_len(data);
    if obs == 0 || !src.len().is_multiple_of(obs) {
        return Err(BcError::Dataset(format!(
            "batch holds {} bytes, not a whole number of {obs}-byte observations of {data:?}",
            src.len()
        )));
    }
    let shape = BatchShape::new(src.len() / obs, data);
    let aug = if data.height == input.height && data.width == input.width {
        SacAugmentation::None
    } else {
        SacAugmentation::Crop { size: input.height }
    };
    Ok((aug, shape))
}

/// RAD's random crop of every observation of `src` (observations of shape
/// `data`, concatenated) to `input`, one uniformly random offset per
/// observation from `rng`, written to `dst` (its contents are replaced).
pub fn random_crop<R: Rng>(
    src: &[u8],
    data: PixelShape,
    input: PixelShape,
    rng: &mut R,
    dst: &mut Vec<u8>,
) -> Result<()> {
    let (aug, shape) = sac_crop(src, data, input)?;
    aug.apply_train(src, shape, rng, dst)?;
    Ok(())
}

/// The centre crop of every observation of `src` (observations of shape
/// `data`, concatenated) to `input`, written to `dst` (its contents are replaced).
pub fn centre_crop(
    src: &[u8],
    data: PixelShape,
    input: PixelShape,
    dst: &mut Vec<u8>,
) -> Result<()> {
    let (aug, shape) = sac_crop(src, data, input)?;
    aug.apply_eval(src, shape, dst)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const D: PixelShape = PixelShape {
        channels: 2,
        height: 4,
        width: 5,
    };
    const I: PixelShape = PixelShape {
        channels: 2,
        height: 2,
        width: 2,
    };

    /// One observation of shape `D` with pixel value = 100·c + 10·y + x.
    fn coded() -> Vec<u8> {
        (0..2)
            .flat_map(|c| {
                (0..4).flat_map(move |y| (0..5).map(move |x| (100 * c + 10 * y + x) as u8))
            })
            .collect()
    }

    /// Top-left corner of a crop of `coded()`, after checking every pixel of it.
    fn corner(crop: &[u8]) -> (usize, usize) {
        let (top, left) = ((crop[0] / 10) as usize, (crop[0] % 10) as usize);
        let want: Vec<u8> = (0..2)
            .flat_map(|c| {
                (top..top + 2)
                    .flat_map(move |y| (left..left + 2).map(move |x| (100 * c + 10 * y + x) as u8))
            })
            .collect();
        assert_eq!(crop, want, "crop at ({top}, {left})");
        (top, left)
    }

    #[test]
    fn crops_pick_the_right_pixels() {
        let src = coded();
        let mut dst = vec![7; 3];
        centre_crop(&src, D, I, &mut dst).unwrap();
        assert_eq!(dst, [11, 12, 21, 22, 111, 112, 121, 122]);
        // Same size: the frames pass through.
        centre_crop(&src, D, D, &mut dst).unwrap();
        assert_eq!(dst, src);
        // Every sample of a batch gets a whole window of its own frame.
        let two: Vec<u8> = src.iter().chain(src.iter()).copied().collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        random_crop(&two, D, I, &mut rng, &mut dst).unwrap();
        assert_eq!(dst.len(), 2 * obs_len(I));
        for crop in dst.chunks(obs_len(I)) {
            corner(crop);
        }
        // A batch that is not whole observations is an error, not a panic.
        assert!(centre_crop(&src[1..], D, I, &mut dst).is_err());
        assert!(random_crop(&two[..30], D, I, &mut rng, &mut dst).is_err());
    }

    #[test]
    fn random_offsets_cover_the_range() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let batch: Vec<u8> = (0..500).flat_map(|_| coded()).collect();
        let mut dst = Vec::new();
        random_crop(&batch, D, I, &mut rng, &mut dst).unwrap();
        let seen: std::collections::BTreeSet<(usize, usize)> =
            dst.chunks(obs_len(I)).map(corner).collect();
        assert_eq!(seen.len(), 3 * 4);
    }

    #[test]
    fn shape_errors_say_what_to_do() {
        let e =
            check_shapes(D, PixelShape { channels: 9, ..I }, AugmentationKind::None).unwrap_err();
        assert!(e.to_string().contains("frame_stack"), "{e}");
        let e = check_shapes(I, D, AugmentationKind::None).unwrap_err();
        assert!(e.to_string().contains("smaller"), "{e}");
        let e = check_shapes(D, D, AugmentationKind::Crop).unwrap_err();
        assert!(e.to_string().contains("random crop"), "{e}");
        let e = check_shapes(D, PixelShape { width: 3, ..I }, AugmentationKind::None).unwrap_err();
        assert!(e.to_string().contains("square"), "{e}");
        let mut dst = Vec::new();
        let e = centre_crop(&coded(), D, PixelShape { width: 3, ..I }, &mut dst).unwrap_err();
        assert!(matches!(e, BcError::ObservationShape { .. }), "{e}");
        check_shapes(D, D, AugmentationKind::None).unwrap();
        check_shapes(D, I, AugmentationKind::Crop).unwrap();
    }
}
