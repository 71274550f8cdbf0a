//! What behaviour cloning reads: the [`BcDataset`] trait over stacked u8
//! frames and actions, the validation [`Split`], and [`InMemoryDataset`], a
//! plain vector-backed dataset (synthetic tests, small experiments).
//! Observation shapes are rlatte-encoder's [`PixelShape`]; [`obs_len`] gives
//! their size in bytes.
//!
//! rlatte-sac's saved replay buffer is adapted to [`BcDataset`] in
//! [`crate::sac::ReplayDataset`].

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::ValidationSplit;
use crate::error::{BcError, Result};

/// Shape of one stacked observation, channels-first `[3k, height, width]`, u8:
/// rlatte-encoder's type, shared with the encoder the policy is built on.
pub use rlatte_encoder::PixelShape;

/// Bytes of one u8 observation of `shape` (`channels · height · width`).
pub fn obs_len(shape: PixelShape) -> usize {
    shape.channels * shape.height * shape.width
}

/// A read-only set of (stacked frames, action) pairs grouped in episodes.
pub trait BcDataset {
    /// Number of transitions.
    fn len(&self) -> usize;

    /// True when the dataset holds no transition.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Shape of one stacked observation.
    fn obs_shape(&self) -> PixelShape;

    /// Dimensions of one action (actions lie in [-1, 1]).
    fn action_dim(&self) -> usize;

    /// Episode of transition `index` (any id; transitions of one episode share it).
    fn episode(&self, index: usize) -> usize;

    /// Append the observation ([`obs_len`]`(obs_shape())` bytes) and the action
    /// (`action_dim()` values) of transition `index` to the two buffers.
    fn append(&self, index: usize, obs: &mut Vec<u8>, actions: &mut Vec<f32>) -> Result<()>;

    /// [`append`](BcDataset::append) for every index of `indices`, in order
    /// (override when a batched read is cheaper).
    fn append_batch(
        &self,
        indices: &[usize],
        obs: &mut Vec<u8>,
        actions: &mut Vec<f32>,
    ) -> Result<()> {
        indices
            .iter()
            .try_for_each(|&i| self.append(i, obs, actions))
    }

    /// Append only the actions of `indices` (override when reading
    /// observations is expensive; used to validate every action).
    fn append_actions(&self, indices: &[usize], actions: &mut Vec<f32>) -> Result<()> {
        let mut obs = Vec::new();
        self.append_batch(indices, &mut obs, actions)
    }
}

/// Indices of the training and validation transitions, both sorted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    /// Transitions to train on.
    pub train: Vec<usize>,
    /// Held-out transitions.
    pub validation: Vec<usize>,
}

impl Split {
    /// Split `data` as `how` says, reproducibly from `seed`. Both parts are non-empty.
    pub fn new(data: &dyn BcDataset, how: ValidationSplit, seed: u64) -> Result<Split> {
        let n = data.len();
        if n < 2 {
            return Err(BcError::Dataset(format!(
                "{n} transitions: need at least 2 to hold out a validation set"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let held_out: Vec<bool> = match how {
            ValidationSplit::ByIndex { fraction } => {
                let k = held_out_count(n, fraction);
                let mut idx: Vec<usize> = (0..n).collect();
                idx.shuffle(&mut rng);
                let mut mask = vec![false; n];
                for &i in &idx[..k] {
                    mask[i] = true;
                }
                mask
            }
            ValidationSplit::ByEpisode { fraction } => {
                let mut episodes: Vec<usize> = (0..n).map(|i| data.episode(i)).collect();
                episodes.sort_unstable();
                episodes.dedup();
                if episodes.len() < 2 {
                    return Err(BcError::Dataset(format!(
                        "{} episode(s): a split by episode needs at least 2; \
                         collect more episodes or split by index",
                        episodes.len()
                    )));
                }
                let k = held_out_count(episodes.len(), fraction);
                episodes.shuffle(&mut rng);
                let mut chosen = episodes[..k].to_vec();
                chosen.sort_unstable();
                (0..n)
                    .map(|i| chosen.binary_search(&data.episode(i)).is_ok())
                    .collect()
            }
        };
        let (validation, train): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| held_out[i]);
        Ok(Split { train, validation })
    }
}

/// round(fraction · n), at least 1 and at most n − 1.
fn held_out_count(n: usize, fraction: f64) -> usize {
    ((fraction * n as f64).round() as usize).clamp(1, n - 1)
}

/// Check every action of `data` is finite and within [-1, 1].
pub fn check_actions(data: &dyn BcDataset) -> Result<()> {
    let mut act = Vec::new();
    let all: Vec<usize> = (0..data.len()).collect();
    let dim = data.action_dim();
    for chunk in all.chunks(256) {
        act.clear();
        data.append_actions(chunk, &mut act)?;
        if let Some(k) = act.iter().position(|a| !(a.is_finite() && a.abs() <= 1.0)) {
            return Err(BcError::ActionRange {
                index: chunk[k / dim],
                value: act[k],
            });
        }
    }
    Ok(())
}

/// Transitions held in memory: observations, actions and episode ids.
#[derive(Debug, Clone, PartialEq)]
pub struct InMemoryDataset {
    shape: PixelShape,
    action_dim: usize,
    obs: Vec<u8>,
    actions: Vec<f32>,
    episodes: Vec<usize>,
}

impl InMemoryDataset {
    /// An empty dataset for observations of `shape` and actions of `action_dim` values.
    pub fn new(shape: PixelShape, action_dim: usize) -> Result<Self> {
        if obs_len(shape) == 0 || action_dim == 0 {
            return Err(BcError::Dataset(format!(
                "observation shape {shape:?} and action_dim {action_dim} must be non-empty"
            )));
        }
        Ok(Self {
            shape,
            action_dim,
            obs: Vec::new(),
            actions: Vec::new(),
            episodes: Vec::new(),
        })
    }

    /// Add one transition; lengths must match the shape and action dimension.
    pub fn push(&mut self, obs: &[u8], action: &[f32], episode: usize) -> Result<()> {
        if obs.len() != obs_len(self.shape) {
            return Err(BcError::Dataset(format!(
                "observation has {} bytes, the dataset's shape {:?} needs {}",
                obs.len(),
                self.shape,
                obs_len(self.shape)
            )));
        }
        if action.len() != self.action_dim {
            return Err(BcError::ActionDim {
                data: action.len(),
                policy: self.action_dim,
            });
        }
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        self.episodes.push(episode);
        Ok(())
    }
}

impl BcDataset for InMemoryDataset {
    fn len(&self) -> usize {
        self.episodes.len()
    }

    fn obs_shape(&self) -> PixelShape {
        self.shape
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn episode(&self, index: usize) -> usize {
        self.episodes[index]
    }

    fn append(&self, index: usize, obs: &mut Vec<u8>, actions: &mut Vec<f32>) -> Result<()> {
        if index >= self.len() {
            return Err(BcError::Dataset(format!(
                "transition {index} out of range (len {})",
                self.len()
            )));
        }
        let o = obs_len(self.shape);
        obs.extend_from_slice(&self.obs[index * o..(index + 1) * o]);
        let a = self.action_dim;
        actions.extend_from_slice(&self.actions[index * a..(index + 1) * a]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(episodes: usize, per_episode: usize) -> InMemoryDataset {
        let shape = PixelShape {
            channels: 3,
            height: 2,
            width: 2,
        };
        let mut d = InMemoryDataset::new(shape, 1).unwrap();
        for e in 0..episodes {
            for t in 0..per_episode {
                d.push(&[t as u8; 12], &[0.5], e).unwrap();
            }
        }
        d
    }

    #[test]
    fn split_by_episode_keeps_episodes_whole() {
        let d = data(10, 7);
        let s = Split::new(&d, ValidationSplit::ByEpisode { fraction: 0.2 }, 3).unwrap();
        assert_eq!(s.validation.len(), 14);
        assert_eq!(s.train.len() + s.validation.len(), 70);
        let val_eps: std::collections::BTreeSet<usize> =
            s.validation.iter().map(|&i| d.episode(i)).collect();
        assert_eq!(val_eps.len(), 2);
        assert!(s.train.iter().all(|&i| !val_eps.contains(&d.episode(i))));
        // Same seed, same split; another seed, (here) another split.
        assert_eq!(
            s,
            Split::new(&d, ValidationSplit::ByEpisode { fraction: 0.2 }, 3).unwrap()
        );
    }

    #[test]
    fn split_by_index_and_errors() {
        let d = data(1, 20);
        let s = Split::new(&d, ValidationSplit::ByIndex { fraction: 0.1 }, 0).unwrap();
        assert_eq!(s.validation.len(), 2);
        let err = Split::new(&d, ValidationSplit::ByEpisode { fraction: 0.1 }, 0).unwrap_err();
        assert!(err.to_string().contains("at least 2"), "{err}");
    }

    #[test]
    fn push_checks_lengths_and_actions_are_checked() {
        let mut d = data(1, 1);
        assert!(d.push(&[0; 11], &[0.0], 0).is_err());
        assert!(matches!(
            d.push(&[0; 12], &[0.0, 0.0], 0),
            Err(BcError::ActionDim { .. })
        ));
        check_actions(&d).unwrap();
        d.push(&[0; 12], &[1.5], 0).unwrap();
        assert!(matches!(
            check_actions(&d),
            Err(BcError::ActionRange { index: 1, .. })
        ));
    }
}
