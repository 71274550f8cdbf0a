//! Behaviour cloning on a synthetic dataset with a known expert: the
//! validation NLL must fall well below its start and the cloned actions must
//! come close to the expert's, with and without random crop; plus the
//! observer's checkpoint protocol and the dataset/policy mismatch errors.
//!
//! The policy here is a tiny conv actor (RAD's squashed-Gaussian head on a
//! two-layer conv trunk with global average pooling) so the test runs in seconds.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::Conv2dConfig;
use rlatte_bc::synthetic::{expert_action, synthetic_dataset, SyntheticSpec};
use rlatte_bc::{
    run_study, train_run, AugmentationKind, BcConfig, BcDataset, BcError, BcObserver, BcPolicy,
    ClonedPolicy, EpochMetrics, GaussianHead, NoObserver, PixelShape, RunId, Split,
    ValidationSplit,
};

struct TinyActor {
    conv1: candle_nn::Conv2d,
    conv2: candle_nn::Conv2d,
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
    vars: Vec<Var>,
    input: PixelShape,
}

impl TinyActor {
    fn new(input: PixelShape) -> TinyActor {
        // seeded (candle's own VarMap draws from an unseeded generator, which
        // made this learning test's outcome vary from run to run)
        let group = rlatte_nn::ParamGroup::new(5, &Device::Cpu);
        let vb = group.vb();
        let s2 = Conv2dConfig {
            stride: 2,
            ..Default::default()
        };
        let conv1 = candle_nn::conv2d(input.channels, 16, 3, s2, vb.pp("conv1")).unwrap();
        let conv2 = candle_nn::conv2d(16, 16, 3, Default::default(), vb.pp("conv2")).unwrap();
        let fc1 = candle_nn::linear(16, 32, vb.pp("fc1")).unwrap();
        // A small output layer, as RAD's orthogonal init with zero bias: μ ≈ 0, log σ ≈ −4.
        let w2 = vb
            .pp("fc2")
            .get_with_hints(
                (4, 32),
                "weight",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.01,
                },
            )
            .unwrap();
        let b2 = vb
            .pp("fc2")
            .get_with_hints(4, "bias", candle_nn::Init::Const(0.0))
            .unwrap();
        let fc2 = candle_nn::Linear::new(w2, Some(b2));
        TinyActor {
            conv1,
            conv2,
            fc1,
            fc2,
            vars: group.vars(),
            input,
        }
    }
}

impl BcPolicy for TinyActor {
    fn input_shape(&self) -> PixelShape {
        self.input
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn device(&self) -> Device {
        Device::Cpu
    }
    fn gaussian(&self, obs: &Tensor) -> rlatte_bc::Result<GaussianHead> {
        let x = ((obs.to_dtype(DType::F32)? / 255.0)? - 0.5)?;
        let x = self.conv1.forward(&x)?.relu()?;
        // global average pooling: the expert is a function of channel means
        let x = self.conv2.forward(&x)?.relu()?.mean((2, 3))?;
        let x = self.fc1.forward(&x)?.relu()?;
        let out = self.fc2.forward(&x)?;
        let mu = out.narrow(1, 0, 2)?;
        let raw = out.narrow(1, 2, 2)?;
        // RAD: log σ = −10 + ½ (2 − (−10)) (tanh(raw) + 1)
        let log_std = ((raw.tanh()? + 1.0)? * 6.0)?.affine(1.0, -10.0)?;
        Ok(GaussianHead { mu, log_std })
    }
    fn trainable_vars(&self) -> Vec<Var> {
        self.vars.clone()
    }
}

const DATA: PixelShape = PixelShape {
    channels: 9,
    height: 16,
    width: 16,
};

fn dataset() -> rlatte_bc::InMemoryDataset {
    synthetic_dataset(SyntheticSpec {
        shape: DATA,
        episodes: 20,
        episode_len: 40,
        seed: 7,
    })
    .unwrap()
}

fn cfg(aug: AugmentationKind) -> BcConfig {
    BcConfig {
        augmentation: aug,
        lr: 3e-3,
        batch_size: 16,
        epochs: 20,
        seeds: vec![0],
        eval_every_epochs: 10,
        eval_episodes: 2,
        ..BcConfig::default()
    }
}

/// Records epochs and checks the cloned policy at checkpoints against the expert.
#[derive(Default)]
struct Recorder {
    epochs: Vec<EpochMetrics>,
    checkpoints: Vec<usize>,
    episodes_asked: Vec<usize>,
}

impl BcObserver for Recorder {
    fn on_epoch(&mut self, _run: RunId, m: &EpochMetrics) {
        self.epochs.push(*m);
    }
    fn evaluate_return(
        &mut self,
        _run: RunId,
        epoch: usize,
        policy: &ClonedPolicy<'_>,
        episodes: usize,
    ) -> rlatte_bc::Result<Option<f64>> {
        self.checkpoints.push(epoch);
        self.episodes_asked.push(episodes);
        // "Return" = −squared distance to the expert on a few fresh observations.
        let fresh = synthetic_dataset(SyntheticSpec {
            shape: DATA,
            episodes: 1,
            episode_len: 8,
            seed: 99,
        })?;
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        let mut total = 0.0;
        for i in 0..fresh.len() {
            obs.clear();
            act.clear();
            fresh.append(i, &mut obs, &mut act)?;
            let a = policy.act(&obs)?;
            let e = expert_action(&obs, DATA);
            total -= a
                .iter()
                .zip(&e)
                .map(|(x, y)| ((x - y) as f64).powi(2))
                .sum::<f64>();
        }
        Ok(Some(total / fresh.len() as f64))
    }
}

fn check_learns(aug: AugmentationKind, input: PixelShape) {
    let data = dataset();
    let c = cfg(aug);
    let split = Split::new(&data, c.validation, c.split_seed).unwrap();
    let policy = TinyActor::new(input);
    let mut rec = Recorder::default();
    let report = train_run(
        &c,
        RunId { lr: c.lr, seed: 0 },
        &policy,
        &data,
        &split,
        &mut rec,
    )
    .unwrap();
    let start = &report.history[0];
    let end = report.history.last().unwrap();
    assert_eq!(report.history.len(), c.epochs + 1);
    assert_eq!(rec.epochs, report.history);
    eprintln!(
        "{aug:?}: val_nll {:.3} -> {:.3}, val_mse {:.4} -> {:.4}",
        start.val_nll, end.val_nll, start.val_mse, end.val_mse
    );
    // The NLL must drop by a wide margin (nats per transition, 2 action dims).
    assert!(
        end.val_nll < start.val_nll - 2.0,
        "val NLL {} -> {}",
        start.val_nll,
        end.val_nll
    );
    // The expert's actions have mean square ≈ 0.2; the clone must be much closer.
    assert!(
        end.val_mse < 0.02,
        "val MSE {} (start {})",
        end.val_mse,
        start.val_mse
    );
    assert!(start.val_mse > 5.0 * end.val_mse);
    // Checkpoints at 10 and 20 with the configured episodes, and their return improved.
    assert_eq!(rec.checkpoints, [10, 20]);
    assert_eq!(rec.episodes_asked, [2, 2]);
    let returns: Vec<f64> = report.history.iter().filter_map(|m| m.env_return).collect();
    assert_eq!(returns.len(), 2);
    assert!(
        returns[1] > -0.05,
        "distance to expert on fresh data {}",
        -returns[1]
    );
}

#[test]
fn bc_clones_the_synthetic_expert() {
    check_learns(AugmentationKind::None, DATA);
}

#[test]
fn bc_clones_the_synthetic_expert_with_random_crop() {
    check_learns(
        AugmentationKind::Crop,
        PixelShape {
            channels: 9,
            height: 12,
            width: 12,
        },
    );
}

#[test]
fn study_runs_every_lr_and_seed_and_selects_the_best() {
    let data = synthetic_dataset(SyntheticSpec {
        shape: DATA,
        episodes: 4,
        episode_len: 16,
        seed: 1,
    })
    .unwrap();
    let c = BcConfig {
        batch_size: 16,
        epochs: 2,
        seeds: vec![0, 1],
        validation: ValidationSplit::ByEpisode { fraction: 0.25 },
        ..BcConfig::default()
    };
    let lrs = [1e-3, 1e-9];
    let mut built = Vec::new();
    let report = run_study(
        &c,
        &lrs,
        &data,
        &mut |seed| {
            built.push(seed);
            Ok(Box::new(TinyActor::new(DATA)) as Box<dyn BcPolicy>)
        },
        &mut NoObserver,
    )
    .unwrap();
    assert_eq!(built, [0, 1, 0, 1]);
    let ids: Vec<(f64, u64)> = report.runs.iter().map(|r| (r.run.lr, r.run.seed)).collect();
    assert_eq!(ids, [(1e-3, 0), (1e-3, 1), (1e-9, 0), (1e-9, 1)]);
    // An lr of 1e-9 barely moves the weights: 1e-3 must win.
    assert_eq!(report.best_lr, 1e-3);
    assert_eq!(report.best_runs().count(), 2);
}

#[test]
fn mismatched_dataset_and_policy_are_clear_errors() {
    let data = dataset();
    let c = cfg(AugmentationKind::None);
    let split = Split::new(&data, c.validation, 0).unwrap();
    let run = RunId { lr: 1e-3, seed: 0 };
    // Encoder wants 6 channels (2 frames), data has 9 (3 frames).
    let wrong_stack = TinyActor::new(PixelShape {
        channels: 6,
        height: 16,
        width: 16,
    });
    let e = train_run(&c, run, &wrong_stack, &data, &split, &mut NoObserver).unwrap_err();
    assert!(matches!(e, BcError::ObservationShape { .. }), "{e}");
    assert!(
        e.to_string().contains("[9, 16, 16]") && e.to_string().contains("[6, 16, 16]"),
        "{e}"
    );
    // Encoder input larger than the frames.
    let too_big = TinyActor::new(PixelShape {
        channels: 9,
        height: 32,
        width: 32,
    });
    let e = train_run(&c, run, &too_big, &data, &split, &mut NoObserver).unwrap_err();
    assert!(e.to_string().contains("smaller"), "{e}");
    // Crop asked for, but frames already at the encoder size.
    let same = TinyActor::new(DATA);
    let e = train_run(
        &cfg(AugmentationKind::Crop),
        run,
        &same,
        &data,
        &split,
        &mut NoObserver,
    )
    .unwrap_err();
    assert!(e.to_string().contains("random crop"), "{e}");
}
