//! Augmentation tests against naive reference implementations.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_envs::PixelShape;
use rlatte_sac::augment::{crop_with_offsets, shift_with_offsets};
use rlatte_sac::{Augmentation, BatchShape};

fn image(shape: BatchShape) -> Vec<u8> {
    (0..shape.len()).map(|i| (i * 7 % 251) as u8).collect()
}

fn at(v: &[u8], s: BatchShape, b: usize, c: usize, y: usize, x: usize) -> u8 {
    v[((b * s.sample.channels + c) * s.sample.height + y) * s.sample.width + x]
}

#[test]
fn crop_matches_naive_indexing_and_centre_crop_is_centred() {
    let s = BatchShape::new(
        3,
        PixelShape {
            channels: 9,
            height: 100,
            width: 100,
        },
    );
    let src = image(s);
    let offsets = [(0, 16), (8, 8), (16, 0)];
    let mut dst = Vec::new();
    let o = crop_with_offsets(&src, s, 84, &offsets, &mut dst).unwrap();
    assert_eq!((o.sample.height, o.sample.width), (84, 84));
    for (b, &(t, l)) in offsets.iter().enumerate() {
        for c in [0, 4, 8] {
            for (y, x) in [(0, 0), (83, 83), (40, 17)] {
                assert_eq!(at(&dst, o, b, c, y, x), at(&src, s, b, c, y + t, x + l));
            }
        }
    }
    let mut eval = Vec::new();
    Augmentation::Crop { size: 84 }
        .apply_eval(&src, s, &mut eval)
        .unwrap();
    let mut centred = Vec::new();
    crop_with_offsets(&src, s, 84, &[(8, 8); 3], &mut centred).unwrap();
    assert_eq!(eval, centred);
}

#[test]
fn random_crop_is_a_window_shared_by_all_channels() {
    let s = BatchShape::new(
        16,
        PixelShape {
            channels: 3,
            height: 12,
            width: 12,
        },
    );
    let src = image(s);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut dst = Vec::new();
    let o = Augmentation::Crop { size: 8 }
        .apply_train(&src, s, &mut rng, &mut dst)
        .unwrap();
    let mut seen = std::collections::HashSet::new();
    for b in 0..16 {
        let found: Vec<(usize, usize)> = (0..=4)
            .flat_map(|t| (0..=4).map(move |l| (t, l)))
            .filter(|&(t, l)| {
                (0..3).all(|c| {
                    (0..8).all(|y| {
                        (0..8).all(|x| at(&dst, o, b, c, y, x) == at(&src, s, b, c, y + t, x + l))
                    })
                })
            })
            .collect();
        assert_eq!(found.len(), 1, "sample {b}: {found:?}");
        seen.insert(found[0]);
    }
    assert!(seen.len() > 4, "offsets barely vary: {seen:?}");
    assert!(Augmentation::Crop { size: 13 }
        .apply_train(&src, s, &mut rng, &mut dst)
        .is_err());
}

#[test]
fn shift_matches_replicate_pad_then_crop() {
    let s = BatchShape::new(
        4,
        PixelShape {
            channels: 6,
            height: 10,
            width: 11,
        },
    );
    let src = image(s);
    let pad = 4;
    let offsets = [(0, 8), (4, 4), (8, 0), (1, 7)];
    let mut dst = Vec::new();
    shift_with_offsets(&src, s, pad, &offsets, &mut dst).unwrap();
    for (b, &(dy, dx)) in offsets.iter().enumerate() {
        for c in 0..s.sample.channels {
            for y in 0..s.sample.height {
                for x in 0..s.sample.width {
                    // Naive: index into the replicate-padded image.
                    let py = (y + dy) as isize - pad as isize;
                    let px = (x + dx) as isize - pad as isize;
                    let sy = py.clamp(0, s.sample.height as isize - 1) as usize;
                    let sx = px.clamp(0, s.sample.width as isize - 1) as usize;
                    assert_eq!(at(&dst, s, b, c, y, x), at(&src, s, b, c, sy, sx));
                }
            }
        }
    }
    // The centre offset is the identity.
    let mut id = Vec::new();
    shift_with_offsets(&src, s, pad, &[(4, 4); 4], &mut id).unwrap();
    assert_eq!(id, src);
    // Random shifts differ from the input for some samples but keep the shape.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let o = Augmentation::Shift { pad: 4 }
        .apply_train(&src, s, &mut rng, &mut dst)
        .unwrap();
    assert_eq!(o, s);
    assert_ne!(dst, src);
}

#[test]
fn bad_offsets_sizes_and_lengths_are_errors_not_panics() {
    let s = BatchShape::new(
        2,
        PixelShape {
            channels: 3,
            height: 10,
            width: 10,
        },
    );
    let src = image(s);
    let mut dst = Vec::new();
    let err = crop_with_offsets(&src, s, 8, &[(0, 0), (3, 0)], &mut dst).unwrap_err();
    assert!(err.to_string().contains("leaves the image"), "{err}");
    let err = crop_with_offsets(&src, s, 11, &[(0, 0), (0, 0)], &mut dst).unwrap_err();
    assert!(err.to_string().contains("does not fit"), "{err}");
    let err = crop_with_offsets(&src, s, 8, &[(0, 0)], &mut dst).unwrap_err();
    assert!(
        err.to_string().contains("1 offsets for a batch of 2"),
        "{err}"
    );
    let err = crop_with_offsets(&src[1..], s, 8, &[(0, 0), (0, 0)], &mut dst).unwrap_err();
    assert!(err.to_string().contains("bytes"), "{err}");
    let err = shift_with_offsets(&src, s, 2, &[(0, 0), (0, 5)], &mut dst).unwrap_err();
    assert!(err.to_string().contains("leaves the image"), "{err}");
}

#[test]
fn kinds_round_trip_through_their_names_and_match_the_augmentations() {
    use rlatte_sac::AugmentationKind;
    for k in AugmentationKind::ALL {
        assert_eq!(k.as_str().parse::<AugmentationKind>().unwrap(), k);
        let upper = k.to_string().to_uppercase();
        assert_eq!(upper.parse::<AugmentationKind>().unwrap(), k);
    }
    let e = "flip".parse::<AugmentationKind>().unwrap_err().to_string();
    assert!(e.contains("flip") && e.contains("shift"), "{e}");
    assert_eq!(Augmentation::None.kind(), AugmentationKind::None);
    assert_eq!(
        Augmentation::Crop { size: 84 }.kind(),
        AugmentationKind::Crop
    );
    assert_eq!(Augmentation::DRQ_SHIFT.kind(), AugmentationKind::Shift);
}
