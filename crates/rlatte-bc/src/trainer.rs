//! The behaviour-cloning loop: minibatch Adam on −E[log π(a|s)] over the
//! training split, validation NLL and action MSE per epoch, the environment
//! return of the cloned policy at checkpoints through [`BcObserver`], and the
//! learning-rate search × seeds of a study.
//!
//! The library never logs and never writes files: everything goes through the
//! observer, which the caller (the CLI) turns into CSV rows and progress lines.

use candle_core::Tensor;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_nn::{Adam, AdamConfig};

use crate::config::BcConfig;
use crate::dataset::{check_actions, BcDataset, Split};
use crate::error::{BcError, Result};
use crate::loss::{action_squared_error, bc_nll, squashed_gaussian_log_prob};
use crate::policy::{BcPolicy, ClonedPolicy};
use crate::preprocess::{centre_crop, check_shapes, random_crop};
use rlatte_sac::AugmentationKind;

/// Which run of a study a callback is about.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunId {
    /// Learning rate of the run.
    pub lr: f64,
    /// Seed of the run (initialisation, shuffling, crops).
    pub seed: u64,
}

/// Metrics after one epoch (epoch 0 = before any update).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochMetrics {
    /// Epoch number, 0 before training.
    pub epoch: usize,
    /// Mean training loss over the epoch's minibatches (`None` at epoch 0).
    pub train_nll: Option<f64>,
    /// Validation −log π(a|s), mean over held-out transitions.
    pub val_nll: f64,
    /// Validation squared error of tanh(μ) against the action, mean over transitions and action dimensions.
    pub val_mse: f64,
    /// Mean environment return of the cloned policy, at checkpoints the observer evaluated.
    pub env_return: Option<f64>,
}

/// Receives the progress of a study; every method has a do-nothing default.
pub trait BcObserver {
    /// A run starts.
    fn on_run_start(&mut self, _run: RunId) {}

    /// Called after every epoch (and once before training, epoch 0).
    fn on_epoch(&mut self, _run: RunId, _metrics: &EpochMetrics) {}

    /// Environment return of the cloned policy over `episodes` episodes at a
    /// checkpoint (after `epoch`); `Ok(None)` means "not evaluated" (no environment).
    fn evaluate_return(
        &mut self,
        _run: RunId,
        _epoch: usize,
        _policy: &ClonedPolicy<'_>,
        _episodes: usize,
    ) -> Result<Option<f64>> {
        Ok(None)
    }
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoObserver;

impl BcObserver for NoObserver {}

/// History of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    /// Which run.
    pub run: RunId,
    /// Metrics of epochs 0..=epochs.
    pub history: Vec<EpochMetrics>,
}

impl RunReport {
    /// Validation NLL after the last epoch.
    pub fn final_val_nll(&self) -> f64 {
        self.history.last().map_or(f64::NAN, |m| m.val_nll)
    }

    /// Validation action MSE after the last epoch.
    pub fn final_val_mse(&self) -> f64 {
        self.history.last().map_or(f64::NAN, |m| m.val_mse)
    }
}

/// Every run of a study and the learning rate it selected.
#[derive(Debug, Clone, PartialEq)]
pub struct StudyReport {
    /// All runs, in the order they ran (lr-major, then seeds).
    pub runs: Vec<RunReport>,
    /// Learning rate with the lowest final validation NLL averaged over seeds.
    pub best_lr: f64,
}

impl StudyReport {
    /// Runs at the selected learning rate.
    pub fn best_runs(&self) -> impl Iterator<Item = &RunReport> {
        self.runs.iter().filter(move |r| r.run.lr == self.best_lr)
    }
}

/// Check that `data` can train `policy` under `cfg`: config values, shapes,
/// action dimension, and that every action is finite and in [-1, 1].
pub fn check_compatible(cfg: &BcConfig, policy: &dyn BcPolicy, data: &dyn BcDataset) -> Result<()> {
    cfg.validate()?;
    if data.is_empty() {
        return Err(BcError::Dataset("the dataset holds no transition".into()));
    }
    check_shapes(data.obs_shape(), policy.input_shape(), cfg.augmentation)?;
    if data.action_dim() != policy.action_dim() {
        return Err(BcError::ActionDim {
            data: data.action_dim(),
            policy: policy.action_dim(),
        });
    }
    check_actions(data)
}

/// Reusable buffers for building minibatches.
struct Batcher<'d> {
    data: &'d dyn BcDataset,
    raw: Vec<u8>,
    cropped: Vec<u8>,
    actions: Vec<f32>,
}

impl<'d> Batcher<'d> {
    fn new(data: &'d dyn BcDataset) -> Self {
        Self {
            data,
            raw: Vec::new(),
            cropped: Vec::new(),
            actions: Vec::new(),
        }
    }

    /// (obs u8 [B, C, h, w], actions f32 [B, A]) for `indices`; random crops when `rng` is given.
    fn batch(
        &mut self,
        policy: &dyn BcPolicy,
        indices: &[usize],
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<(Tensor, Tensor)> {
        let (data_shape, input) = (self.data.obs_shape(), policy.input_shape());
        self.raw.clear();
        self.actions.clear();
        self.data
            .append_batch(indices, &mut self.raw, &mut self.actions)?;
        match rng {
            Some(rng) => random_crop(&self.raw, data_shape, input, rng, &mut self.cropped)?,
            None => centre_crop(&self.raw, data_shape, input, &mut self.cropped)?,
        }
        let dev = policy.device();
        let b = indices.len();
        let obs = Tensor::from_slice(
            &self.cropped,
            (b, input.channels, input.height, input.width),
            &dev,
        )?;
        let act = Tensor::from_slice(&self.actions, (b, self.data.action_dim()), &dev)?;
        Ok((obs, act))
    }
}

/// Validation NLL and MSE (means) over `indices`, in batches of `batch_size`, centre crops.
pub fn evaluate(
    policy: &dyn BcPolicy,
    data: &dyn BcDataset,
    indices: &[usize],
    batch_size: usize,
) -> Result<(f64, f64)> {
    if indices.is_empty() || batch_size == 0 {
        return Err(BcError::Dataset(
            "evaluation needs at least one transition and batch_size ≥ 1".into(),
        ));
    }
    let mut batcher = Batcher::new(data);
    let (mut nll, mut se) = (0.0f64, 0.0f64);
    for chunk in indices.chunks(batch_size) {
        let (obs, act) = batcher.batch(policy, chunk, None)?;
        let head = policy.gaussian(&obs)?;
        let lp = squashed_gaussian_log_prob(&head.mu.detach(), &head.log_std.detach(), &act)?;
        nll -= lp
            .to_dtype(candle_core::DType::F64)?
            .sum_all()?
            .to_scalar::<f64>()?;
        se += action_squared_error(&head.mu.detach(), &act)?
            .to_dtype(candle_core::DType::F64)?
            .sum_all()?
            .to_scalar::<f64>()?;
    }
    let n = indices.len() as f64;
    Ok((nll / n, se / (n * data.action_dim() as f64)))
}

/// Train one fresh `policy` with learning rate `lr` (seed `seed` drives
/// shuffling and crops; the caller seeded the initialisation) on `split.train`,
/// validating on `split.validation` after every epoch.
pub fn train_run(
    cfg: &BcConfig,
    run: RunId,
    policy: &dyn BcPolicy,
    data: &dyn BcDataset,
    split: &Split,
    observer: &mut dyn BcObserver,
) -> Result<RunReport> {
    check_compatible(cfg, policy, data)?;
    if split.train.is_empty() || split.validation.is_empty() {
        return Err(BcError::Dataset(
            "both the training and the validation split must be non-empty".into(),
        ));
    }
    // rlatte-nn's Adam (torch's update, no weight decay); it names its state
    // per parameter, which BC never saves, so positions serve as names.
    let named = policy
        .trainable_vars()
        .into_iter()
        .enumerate()
        .map(|(i, v)| (format!("param{i:04}"), v))
        .collect();
    let mut opt = Adam::from_named_vars(
        named,
        AdamConfig {
            lr: run.lr,
            beta1: cfg.adam.beta1,
            beta2: cfg.adam.beta2,
            eps: cfg.adam.eps,
        },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(run.seed ^ run.lr.to_bits().rotate_left(17));
    observer.on_run_start(run);

    let (val_nll, val_mse) = evaluate(policy, data, &split.validation, cfg.batch_size)?;
    let first = EpochMetrics {
        epoch: 0,
        train_nll: None,
        val_nll,
        val_mse,
        env_return: None,
    };
    observer.on_epoch(run, &first);
    let mut history = vec![first];

    let mut order = split.train.clone();
    let mut batcher = Batcher::new(data);
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut sum, mut count) = (0.0f64, 0usize);
        for chunk in order.chunks(cfg.batch_size) {
            let crop_rng = (cfg.augmentation == AugmentationKind::Crop).then_some(&mut rng);
            let (obs, act) = batcher.batch(policy, chunk, crop_rng)?;
            let head = policy.gaussian(&obs)?;
            let loss = bc_nll(&head.mu, &head.log_std, &act)?;
            let value = loss.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            if !value.is_finite() {
                return Err(BcError::NonFinite {
                    what: "training loss",
                    epoch,
                    lr: run.lr,
                });
            }
            opt.backward_step(&loss)?;
            sum += value * chunk.len() as f64;
            count += chunk.len();
        }
        let (val_nll, val_mse) = evaluate(policy, data, &split.validation, cfg.batch_size)?;
        if !(val_nll.is_finite() && val_mse.is_finite()) {
            return Err(BcError::NonFinite {
                what: "validation metric",
                epoch,
                lr: run.lr,
            });
        }
        let env_return = if cfg.is_checkpoint(epoch) {
            let cloned = ClonedPolicy::new(policy, data.obs_shape())?;
            observer.evaluate_return(run, epoch, &cloned, cfg.eval_episodes)?
        } else {
            None
        };
        let m = EpochMetrics {
            epoch,
            train_nll: Some(sum / count as f64),
            val_nll,
            val_mse,
            env_return,
        };
        observer.on_epoch(run, &m);
        history.push(m);
    }
    Ok(RunReport { run, history })
}

/// A whole study for one architecture: every learning rate of `lrs` (the
/// search list, or just `[cfg.lr]`) × every seed of `cfg.seeds`, each on a
/// fresh policy from `build(seed)`, all on the same split (`cfg.split_seed`).
/// The selected learning rate has the lowest final validation NLL averaged over seeds.
pub fn run_study(
    cfg: &BcConfig,
    lrs: &[f64],
    data: &dyn BcDataset,
    build: &mut dyn FnMut(u64) -> Result<Box<dyn BcPolicy>>,
    observer: &mut dyn BcObserver,
) -> Result<StudyReport> {
    cfg.validate()?;
    if lrs.is_empty() {
        return Err(BcError::Config("no learning rate to run".into()));
    }
    let split = Split::new(data, cfg.validation, cfg.split_seed)?;
    let mut runs = Vec::new();
    let mut best = (f64::INFINITY, lrs[0]);
    for &lr in lrs {
        let mut total = 0.0;
        for &seed in &cfg.seeds {
            let policy = build(seed)?;
            let report = train_run(
                cfg,
                RunId { lr, seed },
                policy.as_ref(),
                data,
                &split,
                observer,
            )?;
            total += report.final_val_nll();
            runs.push(report);
        }
        let mean = total / cfg.seeds.len() as f64;
        if mean < best.0 {
            best = (mean, lr);
        }
    }
    Ok(StudyReport {
        runs,
        best_lr: best.1,
    })
}
