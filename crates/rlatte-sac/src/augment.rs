//! Image augmentations on batched u8 frame stacks: none, RAD's random crop
//! (centre crop at evaluation) and DrQ's random shift (replicate-pad, then a
//! random crop back to the input size); [`AugmentationKind`], the choice
//! among them without sizes.
//!
//! All functions work on `[batch, channels, height, width]` u8 buffers; one
//! offset is drawn per sample and shared by all its channels (every frame of a
//! stack moves together), as RAD and DrQ do.

use rand::Rng;
use rayon::prelude::*;
use rlatte_envs::PixelShape;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SacError};

/// Which augmentation the agent applies to sampled pixel batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub enum Augmentation {
    /// No augmentation (the paper's R-LAtte and SAC:Pixel runs): the frames
    /// are used at the size stored.
    #[default]
    None,
    /// RAD random crop to `size`×`size` in training, centre crop at evaluation.
    Crop {
        /// Output side in pixels (84 from 100).
        size: usize,
    },
    /// DrQ random shift: replicate-pad by `pad` and crop back to the input size.
    /// Evaluation uses the unshifted observation.
    Shift {
        /// Padding in pixels (4).
        pad: usize,
    },
}

/// Shape of a batch of images, `[batch, channels, height, width]`: `batch`
/// samples of the one image shape, [`PixelShape`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchShape {
    /// Samples.
    pub batch: usize,
    /// Shape of each sample (channels: 3 × stacked frames).
    pub sample: PixelShape,
}

impl BatchShape {
    /// `batch` samples of shape `sample`.
    pub fn new(batch: usize, sample: PixelShape) -> Self {
        Self { batch, sample }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.batch * self.sample.len()
    }

    /// True when the batch holds no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn sample_len(&self) -> usize {
        self.sample.len()
    }
}

/// Which augmentation, without its sizes: the choice a command line, a sweep
/// or a behaviour-cloning study makes (`none`, `crop`, `shift`; in RON
/// `None`, `Crop`, `Shift`); [`Augmentation`] is that choice with its sizes
/// ([`Augmentation::kind`] goes back).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum AugmentationKind {
    /// [`Augmentation::None`].
    #[default]
    None,
    /// [`Augmentation::Crop`] (RAD).
    Crop,
    /// [`Augmentation::Shift`] (DrQ).
    Shift,
}

impl AugmentationKind {
    /// Every kind, the default first.
    pub const ALL: [AugmentationKind; 3] = [
        AugmentationKind::None,
        AugmentationKind::Crop,
        AugmentationKind::Shift,
    ];

    /// The lower-case name (`none`, `crop`, `shift`), as on command lines.
    pub fn as_str(self) -> &'static str {
        match self {
            AugmentationKind::None => "none",
            AugmentationKind::Crop => "crop",
            AugmentationKind::Shift => "shift",
        }
    }
}

impl std::fmt::Display for AugmentationKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for AugmentationKind {
    type Err = SacError;

    /// `none`, `crop` or `shift` (any case).
    fn from_str(s: &str) -> Result<Self> {
        AugmentationKind::ALL
            .into_iter()
            .find(|k| k.as_str().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                SacError::Config(format!(
                    "unknown augmentation `{s}`; use none, crop or shift"
                ))
            })
    }
}

impl Augmentation {
    /// DrQ's shift: replicate-pad 4, crop back.
    pub const DRQ_SHIFT: Augmentation = Augmentation::Shift { pad: 4 };

    /// Which kind of augmentation this is.
    pub fn kind(&self) -> AugmentationKind {
        match self {
            Augmentation::None => AugmentationKind::None,
            Augmentation::Crop { .. } => AugmentationKind::Crop,
            Augmentation::Shift { .. } => AugmentationKind::Shift,
        }
    }

    /// Output `(height, width)` for an input of `(height, width)`.
    pub fn output_hw(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        match *self {
            Augmentation::None | Augmentation::Shift { .. } => Ok((height, width)),
            Augmentation::Crop { size } => {
                if size == 0 || size > height || size > width {
                    Err(SacError::Config(format!(
                        "crop size {size} does not fit a {height}x{width} frame"
                    )))
                } else {
                    Ok((size, size))
                }
            }
        }
    }

    /// Training-time augmentation of `src` into `dst` (resized as needed).
    pub fn apply_train(
        &self,
        src: &[u8],
        shape: BatchShape,
        rng: &mut impl Rng,
        dst: &mut Vec<u8>,
    ) -> Result<BatchShape> {
        check_len(src, shape)?;
        match *self {
            Augmentation::None => {
                dst.clear();
                dst.extend_from_slice(src);
                Ok(shape)
            }
            Augmentation::Crop { size } => {
                self.output_hw(shape.sample.height, shape.sample.width)?;
                let offsets: Vec<(usize, usize)> = (0..shape.batch)
                    .map(|_| {
                        (
                            rng.gen_range(0..=shape.sample.height - size),
                            rng.gen_range(0..=shape.sample.width - size),
                        )
                    })
                    .collect();
                crop_with_offsets(src, shape, size, &offsets, dst)
            }
            Augmentation::Shift { pad } => {
                let offsets: Vec<(usize, usize)> = (0..shape.batch)
                    .map(|_| (rng.gen_range(0..=2 * pad), rng.gen_range(0..=2 * pad)))
                    .collect();
                shift_with_offsets(src, shape, pad, &offsets, dst)
            }
        }
    }

    /// Evaluation-time transform: centre crop for `Crop`, identity otherwise.
    pub fn apply_eval(
        &self,
        src: &[u8],
        shape: BatchShape,
        dst: &mut Vec<u8>,
    ) -> Result<BatchShape> {
        check_len(src, shape)?;
        match *self {
            Augmentation::None | Augmentation::Shift { .. } => {
                dst.clear();
                dst.extend_from_slice(src);
                Ok(shape)
            }
            Augmentation::Crop { size } => {
                self.output_hw(shape.sample.height, shape.sample.width)?;
                let off = (
                    (shape.sample.height - size) / 2,
                    (shape.sample.width - size) / 2,
                );
                let offsets = vec![off; shape.batch];
                crop_with_offsets(src, shape, size, &offsets, dst)
            }
        }
    }
}

fn check_len(src: &[u8], shape: BatchShape) -> Result<()> {
    if src.len() != shape.len() {
        return Err(SacError::Input(format!(
            "image batch has {} bytes, shape {:?} needs {}",
            src.len(),
            shape,
            shape.len()
        )));
    }
    Ok(())
}

/// One offset per sample, each within `0..=max_y` × `0..=max_x`.
fn check_offsets(
    shape: BatchShape,
    offsets: &[(usize, usize)],
    max_y: usize,
    max_x: usize,
) -> Result<()> {
    if offsets.len() != shape.batch {
        return Err(SacError::Input(format!(
            "{} offsets for a batch of {}",
            offsets.len(),
            shape.batch
        )));
    }
    if let Some((i, o)) = offsets
        .iter()
        .enumerate()
        .find(|(_, &(y, x))| y > max_y || x > max_x)
    {
        return Err(SacError::Input(format!(
            "offset {o:?} of sample {i} leaves the image (at most ({max_y}, {max_x}))"
        )));
    }
    Ok(())
}

/// Crop `size`×`size` windows at per-sample `(top, left)` offsets. A window
/// larger than the image, an offset that leaves it, or a wrong number of
/// bytes or offsets is an error.
pub fn crop_with_offsets(
    src: &[u8],
    shape: BatchShape,
    size: usize,
    offsets: &[(usize, usize)],
    dst: &mut Vec<u8>,
) -> Result<BatchShape> {
    check_len(src, shape)?;
    if size == 0 || size > shape.sample.height || size > shape.sample.width {
        return Err(SacError::Input(format!(
            "crop size {size} does not fit {}×{} images",
            shape.sample.height, shape.sample.width
        )));
    }
    check_offsets(
        shape,
        offsets,
        shape.sample.height - size,
        shape.sample.width - size,
    )?;
    let out = BatchShape {
        sample: PixelShape {
            height: size,
            width: size,
            ..shape.sample
        },
        ..shape
    };
    dst.resize(out.len(), 0);
    let (h, w) = (shape.sample.height, shape.sample.width);
    dst.par_chunks_mut(out.sample_len())
        .zip(src.par_chunks(shape.sample_len()))
        .zip(offsets.par_iter())
        .for_each(|((d, s), &(top, left))| {
            for c in 0..shape.sample.channels {
                let plane = &s[c * h * w..(c + 1) * h * w];
                let dplane = &mut d[c * size * size..(c + 1) * size * size];
                for y in 0..size {
                    let row = (top + y) * w + left;
                    dplane[y * size..(y + 1) * size].copy_from_slice(&plane[row..row + size]);
                }
            }
        });
    Ok(out)
}

/// Shift each sample by per-sample offsets `(dy, dx)` in `0..=2·pad` of the
/// replicate-padded image (output pixel `(y, x)` reads input
/// `(clamp(y + dy − pad), clamp(x + dx − pad))`). An offset beyond `2·pad`
/// or a wrong number of bytes or offsets is an error.
pub fn shift_with_offsets(
    src: &[u8],
    shape: BatchShape,
    pad: usize,
    offsets: &[(usize, usize)],
    dst: &mut Vec<u8>,
) -> Result<BatchShape> {
    check_len(src, shape)?;
    check_offsets(shape, offsets, 2 * pad, 2 * pad)?;
    if shape.sample.height == 0 || shape.sample.width == 0 {
        return Err(SacError::Input("shift of an empty image".into()));
    }
    dst.resize(shape.len(), 0);
    let (h, w) = (shape.sample.height, shape.sample.width);
    dst.par_chunks_mut(shape.sample_len())
        .zip(src.par_chunks(shape.sample_len()))
        .zip(offsets.par_iter())
        .for_each(|((d, s), &(dy, dx))| {
            for c in 0..shape.sample.channels {
                let plane = &s[c * h * w..(c + 1) * h * w];
                let dplane = &mut d[c * h * w..(c + 1) * h * w];
                for y in 0..h {
                    let sy = (y + dy).saturating_sub(pad).min(h - 1);
                    let srow = &plane[sy * w..(sy + 1) * w];
                    let drow = &mut dplane[y * w..(y + 1) * w];
                    shift_row(srow, drow, dx as isize - pad as isize);
                }
            }
        });
    Ok(shape)
}

/// `drow[x] = srow[clamp(x + shift, 0, w − 1)]`, with straight copies.
fn shift_row(srow: &[u8], drow: &mut [u8], shift: isize) {
    let w = srow.len() as isize;
    if shift.abs() >= w {
        let v = if shift > 0 {
            srow[srow.len() - 1]
        } else {
            srow[0]
        };
        drow.fill(v);
    } else if shift >= 0 {
        let s = shift as usize;
        let n = srow.len() - s;
        drow[..n].copy_from_slice(&srow[s..]);
        drow[n..].fill(srow[srow.len() - 1]);
    } else {
        let s = (-shift) as usize;
        let n = srow.len() - s;
        drow[..s].fill(srow[0]);
        drow[s..].copy_from_slice(&srow[..n]);
    }
}
