//! A synthetic behaviour-cloning dataset with a known expert, for tests and
//! smoke runs: every channel of a stacked observation is a flat level plus
//! noise, and the expert's action is a fixed smooth function of channel means
//! ([`expert_action`]), so a conv encoder can learn it and any crop keeps it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{obs_len, InMemoryDataset, PixelShape};
use crate::error::{BcError, Result};

/// Size and seed of a synthetic dataset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticSpec {
    /// Observation shape; needs at least 6 channels (two stacked RGB frames).
    pub shape: PixelShape,
    /// Episodes to generate.
    pub episodes: usize,
    /// Transitions per episode.
    pub episode_len: usize,
    /// Seed of the generator.
    pub seed: u64,
}

/// Number of action dimensions of the synthetic expert.
pub const SYNTHETIC_ACTION_DIM: usize = 2;

/// The expert: a₀ = tanh(2 (m₀ − m₅)), a₁ = tanh(2 (m_last − ½)), where m_c is
/// the mean of channel c scaled to [0, 1].
pub fn expert_action(obs: &[u8], shape: PixelShape) -> Vec<f32> {
    let plane = shape.height * shape.width;
    let mean = |c: usize| -> f32 {
        obs[c * plane..(c + 1) * plane]
            .iter()
            .map(|&v| v as f32)
            .sum::<f32>()
            / (plane as f32 * 255.0)
    };
    vec![
        (2.0 * (mean(0) - mean(5))).tanh(),
        (2.0 * (mean(shape.channels - 1) - 0.5)).tanh(),
    ]
}

/// Generate the dataset: levels uniform in [0.1, 0.9] per channel, ±25 noise per pixel.
pub fn synthetic_dataset(spec: SyntheticSpec) -> Result<InMemoryDataset> {
    if spec.shape.channels < 6 || spec.episodes == 0 || spec.episode_len == 0 {
        return Err(BcError::Dataset(format!(
            "synthetic dataset needs ≥ 6 channels and ≥ 1 episode of ≥ 1 step, got {spec:?}"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut data = InMemoryDataset::new(spec.shape, SYNTHETIC_ACTION_DIM)?;
    let plane = spec.shape.height * spec.shape.width;
    let mut obs = vec![0u8; obs_len(spec.shape)];
    for episode in 0..spec.episodes {
        for _ in 0..spec.episode_len {
            for c in 0..spec.shape.channels {
                let level = rng.gen_range(0.1f32..0.9) * 255.0;
                for v in &mut obs[c * plane..(c + 1) * plane] {
                    *v = (level + rng.gen_range(-25.0f32..25.0)).clamp(0.0, 255.0) as u8;
                }
            }
            let action = expert_action(&obs, spec.shape);
            data.push(&obs, &action, episode)?;
        }
    }
    Ok(data)
}
