//! Dreamer's networks and one training step: shapes at 64×64, which
//! optimiser moves which parameters, and a world model that learns.

mod common;

use candle_core::{Device, Module, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rlatte_dreamer::rssm::standard_normal;
use rlatte_dreamer::{DreamerAgent, DreamerConfig, LatentState};

fn max_diff(a: &rlatte_nn::ParamGroup, b: &rlatte_nn::ParamGroup) -> f32 {
    let (ta, tb) = (a.to_tensors().unwrap(), b.to_tensors().unwrap());
    assert_eq!(ta.len(), tb.len());
    ta.iter()
        .map(|(k, v)| {
            (v - &tb[k])
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .fold(0.0, f32::max)
}

#[test]
fn every_part_has_dreamers_shapes_at_64x64() {
    let dev = Device::Cpu;
    let cfg = DreamerConfig::default();
    let agent = DreamerAgent::new(&cfg, 6, 0, &dev).unwrap();
    let wm = agent.world_model();
    assert_eq!(wm.encoder.embed_size(), 1024);
    let frames = vec![128u8; 2 * 3 * 64 * 64];
    let obs = rlatte_dreamer::agent::preprocess(&frames, 2, 64, &dev).unwrap();
    let embed = wm.encoder.forward(&obs).unwrap();
    assert_eq!(embed.dims(), &[2, 1024]);
    let state = LatentState::zeros(&cfg, 2, &dev).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let eps = standard_normal(&mut rng, 2, 30, &dev).unwrap();
    let action = Tensor::zeros((2, 6), candle_core::DType::F32, &dev).unwrap();
    let (post, prior) = wm.rssm.obs_step(&state, &action, &embed, &eps).unwrap();
    assert_eq!(post.deter.dims(), &[2, 200]);
    assert_eq!(post.stoch.dims(), &[2, 30]);
    assert_eq!(prior.std.dims(), &[2, 30]);
    // std = softplus(·) + 0.1 ≥ 0.1
    let min_std = post.std.min_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(min_std >= 0.1, "{min_std}");
    let feat = post.features().unwrap();
    assert_eq!(feat.dims(), &[2, 230]);
    assert_eq!(wm.decoder.forward(&feat).unwrap().dims(), &[2, 3, 64, 64]);
    assert_eq!(wm.reward.forward(&feat).unwrap().dims(), &[2, 1]);
    let next = wm.rssm.img_step(&post, &action, &eps).unwrap();
    assert_eq!(next.features().unwrap().dims(), &[2, 230]);
    // Reward 2×400, value 3×400, actor 4×400 → 2·6 outputs.
    assert_eq!(wm.reward.layers().len(), 3);
    assert_eq!(agent.value_params().names().len(), 2 * 4);
    assert_eq!(agent.actor_params().names().len(), 2 * 5);
    let a = agent
        .act(&frames[..3 * 64 * 64], &mut None, true, &mut rng)
        .unwrap();
    assert_eq!(a.len(), 6);
    assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
}

#[test]
fn the_actor_step_moves_the_actor_and_never_the_world_model() {
    let dev = Device::Cpu;
    let cfg = common::tiny_config();
    let replay = common::point_replay(3, 12);
    let batch = replay
        .sample(3, 6, &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    let mut a = DreamerAgent::new(&cfg, 1, 5, &dev).unwrap();
    let frozen_actor = DreamerConfig {
        actor_lr: 0.0,
        ..cfg.clone()
    };
    let mut b = DreamerAgent::new(&frozen_actor, 1, 5, &dev).unwrap();
    let before = DreamerAgent::new(&cfg, 1, 5, &dev).unwrap();
    let ma = a
        .train_step(&batch, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap();
    let mb = b
        .train_step(&batch, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap();
    // The actor's gradient flows through the dynamics (its norm is non-zero),
    // the actor moves, and the world model and value end up exactly where
    // they would with a frozen actor: only their own losses moved them.
    assert!(ma.grad_norms[1] > 0.0);
    assert_eq!(ma.model_loss, mb.model_loss);
    assert!(max_diff(a.actor_params(), before.actor_params()) > 0.0);
    assert_eq!(max_diff(b.actor_params(), before.actor_params()), 0.0);
    assert_eq!(max_diff(a.model_params(), b.model_params()), 0.0);
    assert_eq!(max_diff(a.value_params(), b.value_params()), 0.0);
    assert!(max_diff(a.model_params(), before.model_params()) > 0.0);
    assert!(max_diff(a.value_params(), before.value_params()) > 0.0);
    assert_eq!(ma.train_step, 0);
    assert_eq!(a.train_steps(), 1);
}

#[test]
fn the_world_model_loss_falls_well_below_its_start() {
    let dev = Device::Cpu;
    let replay = common::point_replay(4, 16);
    // −log p of a unit-variance Gaussian never falls below ½ log 2π per
    // value (12,288 image values and one reward per step): measure the rest.
    let floor = (3 * 64 * 64 + 1) as f32 * rlatte_dreamer::distributions::HALF_LOG_2PI as f32;
    let run = |model_lr: f64| -> (f32, f32) {
        let cfg = DreamerConfig {
            model_lr,
            ..common::tiny_config()
        };
        let mut agent = DreamerAgent::new(&cfg, 1, 3, &dev).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let fixed = replay
            .sample(4, 8, &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        let start = agent
            .model_loss(&fixed, &mut ChaCha8Rng::seed_from_u64(0))
            .unwrap();
        for _ in 0..40 {
            let b = replay.sample(4, 8, &mut rng).unwrap();
            let m = agent.train_step(&b, &mut rng).unwrap();
            assert!(m.model_loss.is_finite() && m.actor_loss.is_finite());
        }
        let end = agent
            .model_loss(&fixed, &mut ChaCha8Rng::seed_from_u64(0))
            .unwrap();
        (start - floor, end - floor)
    };
    let (start, end) = run(3e-3);
    println!("world-model loss above its floor: {start} -> {end}");
    assert!(start > 100.0, "{start}");
    assert!(
        end < 0.5 * start,
        "model loss above its floor {start} -> {end}"
    );
    let (start0, end0) = run(0.0);
    assert_eq!(
        start0, end0,
        "with a zero model learning rate nothing may change"
    );
}
