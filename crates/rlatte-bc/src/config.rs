//! Configuration of a behaviour-cloning study: which architecture, which
//! augmentation, the optimiser, the learning-rate search, the validation split,
//! seeds and evaluation (the paper's Appendix A: Adam betas (0.9, 0.999),
//! batch 128, learning rates searched over 3e-4, 1e-3 and 3e-3).
//!
//! Choices the paper does not fix are marked *(ours)*: the number of epochs,
//! the validation fraction and how it is split, the checkpoint interval.

use rlatte_nn::kernels::Compute;
use rlatte_sac::AugmentationKind;
use serde::{Deserialize, Serialize};

use crate::error::{BcError, Result};

/// The encoder in front of the actor's MLP: the three architectures of Figure 4
/// are `RLatte { num_filters: 32 }`, `Pixel { num_filters: 32 }` with crop and
/// `Pixel { num_filters: 64 }` with crop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum BcArchitecture {
    /// The R-LAtte attention encoder (shared per-frame conv, two streams, attention, σ-scaling).
    RLatte {
        /// Filters of the f/g streams (32 in the paper).
        num_filters: usize,
    },
    /// The SAC-AE / RAD pixel encoder (RAD's architecture, "w/o Attention Module").
    Pixel {
        /// Filters of every conv layer (32 or the wide 64).
        num_filters: usize,
    },
}

impl Default for BcArchitecture {
    fn default() -> Self {
        BcArchitecture::RLatte { num_filters: 32 }
    }
}

impl BcArchitecture {
    /// Number of conv filters of the architecture.
    pub fn num_filters(&self) -> usize {
        match *self {
            BcArchitecture::RLatte { num_filters } | BcArchitecture::Pixel { num_filters } => {
                num_filters
            }
        }
    }

    /// Short label used in CSV files and tables, e.g. `rlatte-32`, `pixel-64`.
    pub fn label(&self) -> String {
        match *self {
            BcArchitecture::RLatte { num_filters } => format!("rlatte-{num_filters}"),
            BcArchitecture::Pixel { num_filters } => format!("pixel-{num_filters}"),
        }
    }
}

/// Adam's moment coefficients and ε; the learning rate lives in [`BcConfig`].
/// No weight decay (plain Adam).
///
/// Not `rlatte_nn::AdamConfig`, on purpose: that type carries `lr`, which here
/// is set per run by [`BcConfig::lr`] or [`BcConfig::lr_search`]. Nested in
/// [`BcConfig`], its `adam.lr` would either be a field silently overridden at
/// run time or, replacing `lr`, would take rlatte-nn's torch default (1e-3,
/// not the paper's 3e-4) whenever a config file gives `adam` partially, since
/// serde fills a nested struct's missing fields from that struct's `Default`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// First-moment decay (0.9).
    pub beta1: f64,
    /// Second-moment decay (0.999).
    pub beta2: f64,
    /// ε added to the root of the second moment (1e-8).
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// How the held-out validation set is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum ValidationSplit {
    /// Hold out whole episodes (a `fraction` of them, at least one, chosen with
    /// `split_seed`), so no validation frame has a near-duplicate neighbour in
    /// training. The default *(ours)*.
    ByEpisode {
        /// Fraction of episodes held out, in (0, 1).
        fraction: f64,
    },
    /// Hold out a random `fraction` of the transitions, ignoring episodes.
    ByIndex {
        /// Fraction of transitions held out, in (0, 1).
        fraction: f64,
    },
}

impl Default for ValidationSplit {
    fn default() -> Self {
        ValidationSplit::ByEpisode { fraction: 0.1 }
    }
}

/// Everything one behaviour-cloning study needs, for one architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    /// Encoder of the cloned actor.
    pub architecture: BcArchitecture,
    /// Augmentation of training batches: `None` or `Crop` (`Shift` is not
    /// offered for behaviour cloning; [`BcConfig::validate`] refuses it).
    ///
    /// Dataset frames may be larger than the encoder input (RAD renders
    /// 100×100 and crops to 84×84). `Crop` is RAD's random crop to the
    /// encoder input in training (one offset per sample); validation and the
    /// environment evaluation always use the deterministic centre crop
    /// (identity when the sizes match), so `None` means "centre crop
    /// everywhere" *(ours: the paper runs R-LAtte without augmentation and
    /// does not say how its input was sized)*.
    pub augmentation: AugmentationKind,
    /// Learning rate when no search is run (3e-4, best for every architecture in the paper).
    pub lr: f64,
    /// Learning rates tried by the search ({1e-3, 3e-4, 3e-3}).
    pub lr_search: Vec<f64>,
    /// Adam settings.
    pub adam: AdamConfig,
    /// Minibatch size (128).
    pub batch_size: usize,
    /// Passes over the training split *(ours: 10)*.
    pub epochs: usize,
    /// Validation split (10 % of episodes by default).
    pub validation: ValidationSplit,
    /// Seed of the validation split, shared by every run of a study so all
    /// architectures, learning rates and seeds see the same split.
    pub split_seed: u64,
    /// Seeds of the repeated runs (3 in the paper).
    pub seeds: Vec<u64>,
    /// Episodes of each environment evaluation of the cloned policy (10).
    pub eval_episodes: usize,
    /// Evaluate the environment return every this many epochs, and after the
    /// last one; 0 evaluates only after the last epoch *(ours: 5)*.
    pub eval_every_epochs: usize,
    /// How the cloned actor is computed (fp32 on the fast kernels by
    /// default; `precision: Bf16` for the experimental bf16 convolutions).
    pub compute: Compute,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            architecture: BcArchitecture::default(),
            augmentation: AugmentationKind::None,
            lr: 3e-4,
            lr_search: vec![1e-3, 3e-4, 3e-3],
            adam: AdamConfig::default(),
            batch_size: 128,
            epochs: 10,
            validation: ValidationSplit::default(),
            split_seed: 0,
            seeds: vec![0, 1, 2],
            eval_episodes: 10,
            eval_every_epochs: 5,
            compute: Compute::default(),
        }
    }
}

impl BcConfig {
    /// The three architectures of Figure 4, with the augmentation the paper gives each.
    pub fn figure4() -> Vec<BcConfig> {
        vec![
            BcConfig {
                architecture: BcArchitecture::RLatte { num_filters: 32 },
                augmentation: AugmentationKind::None,
                ..BcConfig::default()
            },
            BcConfig {
                architecture: BcArchitecture::Pixel { num_filters: 32 },
                augmentation: AugmentationKind::Crop,
                ..BcConfig::default()
            },
            BcConfig {
                architecture: BcArchitecture::Pixel { num_filters: 64 },
                augmentation: AugmentationKind::Crop,
                ..BcConfig::default()
            },
        ]
    }

    /// Whether the environment return is evaluated after `epoch` (1-based).
    pub fn is_checkpoint(&self, epoch: usize) -> bool {
        epoch == self.epochs || epoch.checked_rem(self.eval_every_epochs) == Some(0)
    }

    /// Check every value; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(BcError::Config(msg));
        if self.architecture.num_filters() == 0 {
            return bad("architecture.num_filters must be at least 1".into());
        }
        if self.augmentation == AugmentationKind::Shift {
            return bad(
                "augmentation must be none or crop for behaviour cloning (no shift)".into(),
            );
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("lr must be positive and finite, got {}", self.lr));
        }
        if let Some(lr) = self
            .lr_search
            .iter()
            .find(|lr| !(lr.is_finite() && **lr > 0.0))
        {
            return bad(format!("lr_search values must be positive, got {lr}"));
        }
        let AdamConfig { beta1, beta2, eps } = self.adam;
        if !(0.0..1.0).contains(&beta1) || !(0.0..1.0).contains(&beta2) {
            return bad(format!(
                "adam betas must lie in [0, 1), got ({beta1}, {beta2})"
            ));
        }
        if !(eps.is_finite() && eps > 0.0) {
            return bad(format!("adam.eps must be positive, got {eps}"));
        }
        if self.batch_size == 0 {
            return bad("batch_size must be at least 1".into());
        }
        if self.epochs == 0 {
            return bad("epochs must be at least 1".into());
        }
        let fraction = match self.validation {
            ValidationSplit::ByEpisode { fraction } | ValidationSplit::ByIndex { fraction } => {
                fraction
            }
        };
        if !(fraction > 0.0 && fraction < 1.0) {
            return bad(format!(
                "validation fraction must lie strictly between 0 and 1, got {fraction}"
            ));
        }
        if self.seeds.is_empty() {
            return bad("seeds must hold at least one seed".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_is_refused_for_behaviour_cloning() {
        for a in [AugmentationKind::None, AugmentationKind::Crop] {
            let c = BcConfig {
                augmentation: a,
                ..BcConfig::default()
            };
            c.validate().unwrap();
        }
        let c = BcConfig {
            augmentation: AugmentationKind::Shift,
            ..BcConfig::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("none or crop"), "{e}");
    }

    #[test]
    fn defaults_follow_appendix_a() {
        let c = BcConfig::default();
        assert_eq!(c.lr, 3e-4);
        assert_eq!(c.lr_search, vec![1e-3, 3e-4, 3e-3]);
        assert_eq!(
            c.adam,
            AdamConfig {
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8
            }
        );
        assert_eq!(c.batch_size, 128);
        assert_eq!(c.seeds.len(), 3);
        assert_eq!(c.eval_episodes, 10);
        c.validate().unwrap();
        let f4 = BcConfig::figure4();
        assert_eq!(
            f4.iter()
                .map(|c| c.architecture.label())
                .collect::<Vec<_>>(),
            ["rlatte-32", "pixel-32", "pixel-64"]
        );
        assert_eq!(f4[1].augmentation, AugmentationKind::Crop);
    }

    #[test]
    fn validate_names_the_bad_field() {
        let c = BcConfig {
            batch_size: 0,
            ..BcConfig::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("batch_size"));
        let c = BcConfig {
            validation: ValidationSplit::ByIndex { fraction: 1.0 },
            ..BcConfig::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("validation fraction"));
        let c = BcConfig {
            lr: -1.0,
            ..BcConfig::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("lr"));
    }

    #[test]
    fn checkpoints() {
        let c = BcConfig {
            epochs: 7,
            eval_every_epochs: 3,
            ..BcConfig::default()
        };
        let at: Vec<usize> = (1..=7).filter(|&e| c.is_checkpoint(e)).collect();
        assert_eq!(at, [3, 6, 7]);
        let c = BcConfig {
            epochs: 4,
            eval_every_epochs: 0,
            ..BcConfig::default()
        };
        assert_eq!(
            (1..=4).filter(|&e| c.is_checkpoint(e)).collect::<Vec<_>>(),
            [4]
        );
    }

    #[test]
    fn serde_rejects_unknown_fields() {
        let json = r#"{"lr": 0.001, "bogus": 1}"#;
        assert!(serde_json::from_str::<BcConfig>(json).is_err());
        let c: BcConfig = serde_json::from_str(
            r#"{"architecture": {"Pixel": {"num_filters": 64}}, "augmentation": "Crop"}"#,
        )
        .unwrap();
        assert_eq!(c.architecture, BcArchitecture::Pixel { num_filters: 64 });
        assert_eq!(c.batch_size, 128);
    }
}
