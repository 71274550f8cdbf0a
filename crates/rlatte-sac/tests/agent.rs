//! Agent tests: losses against a hand computation in f64 from the networks'
//! own weights, target entropy and the α step, the tied trunk's gradients,
//! Polyak rates and update frequencies, non-finite detection, the
//! agent-state round trip, and acting on the rayon pool.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig, RLatteConfig};
use rlatte_envs::PixelShape;
use rlatte_nn::squashed_gaussian::standard_normal;
use rlatte_sac::{
    AgentObsSpec, Augmentation, Batch, ObsRef, ObservationConfig, PixelObservationConfig, SacAgent,
    SacConfig, SacError,
};

const DEV: Device = Device::Cpu;

fn vals(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(candle_core::DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// A plain-Rust MLP from a parameter map: `prefix.fc{i}.weight [out, in]`, `.bias`.
fn mlp(params: &BTreeMap<String, Tensor>, prefix: &str, x: &[f64]) -> Vec<f64> {
    let mut h = x.to_vec();
    let mut i = 0;
    while let Some(w) = params.get(&format!("{prefix}.fc{i}.weight")) {
        let b = vals(&params[&format!("{prefix}.fc{i}.bias")]);
        let (out, inp) = w.dims2().unwrap();
        let w = vals(w);
        assert_eq!(inp, h.len());
        let mut y: Vec<f64> = (0..out)
            .map(|o| b[o] + (0..inp).map(|j| w[o * inp + j] * h[j]).sum::<f64>())
            .collect();
        let last = !params.contains_key(&format!("{prefix}.fc{}.weight", i + 1));
        if !last {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        h = y;
        i += 1;
    }
    h
}

/// Manual squashed-Gaussian sample: returns (a, log π).
fn policy(actor: &BTreeMap<String, Tensor>, s: &[f64], eps: &[f64]) -> (Vec<f64>, f64) {
    let out = mlp(actor, "mlp", s);
    let a_dim = out.len() / 2;
    let mut a = vec![0.0; a_dim];
    let mut logp = 0.0;
    for i in 0..a_dim {
        let mu = out[i];
        let log_std = -10.0 + 0.5 * 12.0 * (out[a_dim + i].tanh() + 1.0);
        let u = mu + log_std.exp() * eps[i];
        a[i] = u.tanh();
        logp += -0.5 * eps[i] * eps[i] - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
        logp -= (1.0 - a[i] * a[i] + 1e-6).ln();
    }
    (a, logp)
}

fn q(params: &BTreeMap<String, Tensor>, head: &str, s: &[f64], a: &[f64]) -> f64 {
    let x: Vec<f64> = s.iter().chain(a).copied().collect();
    mlp(params, head, &x)[0]
}

fn state_cfg() -> SacConfig {
    SacConfig {
        hidden_dims: vec![5, 4],
        batch_size: 4,
        ..SacConfig::state()
    }
}

struct HostBatch {
    obs: Vec<f64>,
    next: Vec<f64>,
    action: Vec<f64>,
    reward: Vec<f64>,
    not_term: Vec<f64>,
}

fn state_batch(b: usize, sd: usize, ad: usize, seed: u64) -> (Batch, HostBatch) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(lo..hi)).collect()
    };
    let obs = v(b * sd, -1.0, 1.0);
    let next = v(b * sd, -1.0, 1.0);
    let action = v(b * ad, -0.9, 0.9);
    let reward = v(b, -1.0, 1.0);
    let not_term: Vec<f32> = (0..b).map(|i| if i % 3 == 1 { 0.0 } else { 1.0 }).collect();
    let t = |x: &[f32], c: usize| Tensor::from_slice(x, (b, c), &DEV).unwrap();
    let batch = Batch {
        obs: t(&obs, sd),
        next_obs: t(&next, sd),
        action: t(&action, ad),
        reward: t(&reward, 1),
        not_terminated: t(&not_term, 1),
        obs_extra: Vec::new(),
        next_obs_extra: Vec::new(),
    };
    let f = |x: &[f32]| x.iter().map(|&y| y as f64).collect::<Vec<f64>>();
    (
        batch,
        HostBatch {
            obs: f(&obs),
            next: f(&next),
            action: f(&action),
            reward: f(&reward),
            not_term: f(&not_term),
        },
    )
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
        "{what}: candle {a} vs hand {b}"
    );
}

#[test]
fn critic_and_actor_losses_match_a_hand_computation() {
    let (sd, ad, b) = (3, 2, 4);
    let mut agent = SacAgent::new(&state_cfg(), AgentObsSpec::State(sd), ad, 7, &DEV).unwrap();
    // A few updates so that target != critic and α != its initial value.
    for s in 0..3 {
        let (batch, _) = state_batch(b, sd, ad, 100 + s);
        agent.update(&batch).unwrap();
    }
    let (batch, h) = state_batch(b, sd, ad, 1);
    let mut nrng = ChaCha8Rng::seed_from_u64(9);
    let noise = standard_normal(&[b, ad], &DEV, &mut nrng).unwrap();
    let eps = vals(&noise);
    let critic = agent.critic_params().to_tensors().unwrap();
    let target = agent.target_params().to_tensors().unwrap();
    let actor = agent.actor_params().to_tensors().unwrap();
    let alpha = agent.alpha().unwrap() as f64;
    assert!((alpha - 0.1).abs() > 1e-6, "α should have moved");
    assert_ne!(
        vals(&critic["q1.fc0.weight"]),
        vals(&target["q1.fc0.weight"])
    );

    let ct = agent
        .critic_terms(&batch, std::slice::from_ref(&noise))
        .unwrap();
    let mut loss = 0.0;
    for i in 0..b {
        let s = &h.obs[i * sd..(i + 1) * sd];
        let s2 = &h.next[i * sd..(i + 1) * sd];
        let (a2, logp2) = policy(&actor, s2, &eps[i * ad..(i + 1) * ad]);
        let tv = q(&target, "q1", s2, &a2).min(q(&target, "q2", s2, &a2)) - alpha * logp2;
        let y = h.reward[i] + 0.99 * h.not_term[i] * tv;
        close(vals(&ct.target)[i], y, "target y");
        let a = &h.action[i * ad..(i + 1) * ad];
        let (q1, q2) = (q(&critic, "q1", s, a), q(&critic, "q2", s, a));
        close(vals(&ct.q1)[i], q1, "Q1");
        loss += ((q1 - y).powi(2) + (q2 - y).powi(2)) / b as f64;
    }
    close(vals(&ct.loss)[0], loss, "critic loss");

    let at = agent.actor_terms(&batch.obs, &noise).unwrap();
    let (mut al, mut tl) = (0.0, 0.0);
    for i in 0..b {
        let s = &h.obs[i * sd..(i + 1) * sd];
        let (a, logp) = policy(&actor, s, &eps[i * ad..(i + 1) * ad]);
        let qmin = q(&critic, "q1", s, &a).min(q(&critic, "q2", s, &a));
        al += (alpha * logp - qmin) / b as f64;
        tl += alpha * (-logp - (-(ad as f64))) / b as f64;
    }
    close(vals(&at.actor_loss)[0], al, "actor loss");
    close(vals(&at.alpha_loss)[0], tl, "alpha loss");
}

#[test]
fn target_entropy_and_the_alpha_step() {
    let (sd, ad, b) = (2, 3, 8);
    let mut agent = SacAgent::new(&state_cfg(), AgentObsSpec::State(sd), ad, 3, &DEV).unwrap();
    assert_eq!(agent.target_entropy(), -3.0);
    close(agent.alpha().unwrap() as f64, 0.1, "initial α");
    let (batch, _) = state_batch(b, sd, ad, 5);
    // Reproduce the update's noise: next-action noise first, then the actor's.
    let mut rng = agent.meta().noise_rng.restore();
    let _next = standard_normal(&[b, ad], &DEV, &mut rng).unwrap();
    let noise = standard_normal(&[b, ad], &DEV, &mut rng).unwrap();
    let expected = agent.actor_terms(&batch.obs, &noise).unwrap();
    let g = vals(&expected.alpha_loss)[0]; // = d(alpha_loss)/d(log α), since dα/dlog α = α
    let before = vals(agent.alpha_params().get("log_alpha").unwrap().as_tensor())[0];
    let m = agent.update(&batch).unwrap();
    close(m.alpha_loss.unwrap() as f64, g, "alpha loss of the update");
    let after = vals(agent.alpha_params().get("log_alpha").unwrap().as_tensor())[0];
    // First Adam step: Δ = −lr · g / (|g| + ε) = −lr · sign(g).
    close(after - before, -1e-4 * g.signum(), "log α step");
    close(
        m.entropy.unwrap() as f64,
        -vals(&expected.log_prob.mean_all().unwrap())[0],
        "entropy",
    );
}

fn pixel_cfg(encoder: EncoderConfig) -> SacConfig {
    SacConfig {
        observation: ObservationConfig::Pixels(PixelObservationConfig {
            encoder,
            augmentation: Augmentation::None,
        }),
        hidden_dims: vec![8],
        batch_size: 4,
        ..SacConfig::default()
    }
}

fn tiny_pixel() -> EncoderConfig {
    EncoderConfig::Pixel(PixelEncoderConfig {
        num_filters: 4,
        num_layers: 2,
        feature_dim: 6,
        tanh: true,
    })
}

fn pixel_batch(b: usize, shape: PixelShape, ad: usize, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = b * shape.len();
    let mut px = || {
        let v: Vec<f32> = (0..n).map(|_| rng.gen_range(0..=255u8) as f32).collect();
        Tensor::from_vec(v, (b, shape.channels, shape.height, shape.width), &DEV).unwrap()
    };
    let (obs, next_obs) = (px(), px());
    Batch {
        obs,
        next_obs,
        action: Tensor::full(0.3f32, (b, ad), &DEV).unwrap(),
        reward: Tensor::full(1.0f32, (b, 1), &DEV).unwrap(),
        not_terminated: Tensor::ones((b, 1), candle_core::DType::F32, &DEV).unwrap(),
        obs_extra: Vec::new(),
        next_obs_extra: Vec::new(),
    }
}

fn trunk_vars(agent: &SacAgent) -> Vec<(String, Var)> {
    agent
        .critic_params()
        .named_vars()
        .into_iter()
        .filter(|(n, _)| n.starts_with("encoder.trunk."))
        .collect()
}

fn check_tied_trunk(encoder: EncoderConfig) {
    let shape = PixelShape {
        channels: 9,
        height: 24,
        width: 24,
    };
    let agent =
        SacAgent::new(&pixel_cfg(encoder), AgentObsSpec::Pixels(shape), 2, 1, &DEV).unwrap();
    assert!(
        agent
            .actor_params()
            .names()
            .iter()
            .all(|n| !n.contains("trunk")),
        "{:?}",
        agent.actor_params().names()
    );
    assert!(agent
        .actor_params()
        .names()
        .iter()
        .any(|n| n.starts_with("encoder.head.")));
    let trunk = trunk_vars(&agent);
    assert!(!trunk.is_empty());
    // R-LAtte's σ starts at 0, which blocks the attention stream's gradient:
    // open it so every trunk weight must receive a critic gradient.
    for (n, v) in &trunk {
        if n.ends_with("sigma") {
            v.set(&v.as_tensor().ones_like().unwrap()).unwrap();
        }
    }
    let batch = pixel_batch(4, shape, 2, 0);
    let noise = Tensor::full(0.5f32, (4, 2), &DEV).unwrap();

    let at = agent
        .actor_terms(&agent.trunk(&batch.obs).unwrap(), &noise)
        .unwrap();
    let grads = at.actor_loss.backward().unwrap();
    for (n, v) in &trunk {
        let g = grads.get(v.as_tensor());
        let zero = g.map(|g| vals(g).iter().all(|x| *x == 0.0)).unwrap_or(true);
        assert!(zero, "actor loss reached trunk parameter {n}");
    }
    for (n, v) in agent.actor_params().named_vars() {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("actor parameter {n} got no gradient"));
        if n.ends_with("weight") {
            assert!(
                vals(g).iter().any(|x| *x != 0.0),
                "actor parameter {n} has a zero gradient"
            );
        }
    }
    // The critic loss does reach the trunk.
    let ct = agent
        .critic_terms(&batch, std::slice::from_ref(&noise))
        .unwrap();
    let grads = ct.loss.backward().unwrap();
    for (n, v) in &trunk {
        if n.ends_with("weight") {
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("critic loss missed trunk {n}"));
            assert!(
                vals(g).iter().any(|x| *x != 0.0),
                "critic loss gave trunk {n} a zero gradient"
            );
        }
    }
    // The actor reads the critic's trunk variables (tied, not copied).
    let before = vals(&agent.actor().encoder().trunk(&batch.obs).unwrap());
    for (_, v) in &trunk {
        v.set(&(v.as_tensor() * 0.5).unwrap()).unwrap();
    }
    let actor_view = vals(&agent.actor().encoder().trunk(&batch.obs).unwrap());
    let critic_view = vals(&agent.critic().encoder().trunk(&batch.obs).unwrap());
    assert_eq!(actor_view, critic_view);
    assert_ne!(actor_view, before);
}

#[test]
fn tied_trunk_gets_no_gradient_from_the_actor_loss_pixel_encoder() {
    check_tied_trunk(tiny_pixel());
}

#[test]
fn tied_trunk_gets_no_gradient_from_the_actor_loss_rlatte_encoder() {
    check_tied_trunk(EncoderConfig::RLatte(RLatteConfig {
        frame_filters: 2,
        num_filters: 4,
        num_layers: 2,
        feature_dim: 6,
        ..RLatteConfig::default()
    }));
}

#[test]
fn polyak_rates_and_update_frequencies() {
    let shape = PixelShape {
        channels: 9,
        height: 24,
        width: 24,
    };
    let mut agent = SacAgent::new(
        &pixel_cfg(tiny_pixel()),
        AgentObsSpec::Pixels(shape),
        2,
        2,
        &DEV,
    )
    .unwrap();
    let t0 = agent.target_params().to_tensors().unwrap();
    assert_eq!(
        vals(&t0["q1.fc0.weight"]),
        vals(&agent.critic_params().to_tensors().unwrap()["q1.fc0.weight"])
    );
    let actor0 = agent.actor_params().to_tensors().unwrap();
    let batch = pixel_batch(4, shape, 2, 3);
    let m0 = agent.update(&batch).unwrap();
    assert!(m0.actor_loss.is_some() && m0.alpha_loss.is_some() && m0.target_updated);
    let c1 = agent.critic_params().to_tensors().unwrap();
    let t1 = agent.target_params().to_tensors().unwrap();
    for (name, tau) in [
        ("q1.fc0.weight", 0.01),
        ("q2.fc1.bias", 0.01),
        ("encoder.trunk.convs.0.weight", 0.05),
        ("encoder.head.fc.weight", 0.05),
    ] {
        let (old, new, got) = (vals(&t0[name]), vals(&c1[name]), vals(&t1[name]));
        for i in 0..old.len() {
            let want = (1.0 - tau) * old[i] + tau * new[i];
            assert!(
                (got[i] - want).abs() < 1e-6,
                "{name}[{i}]: {} vs {want}",
                got[i]
            );
        }
        if name.ends_with("weight") {
            assert_ne!(old, new, "{name} did not train");
        }
    }
    assert_ne!(
        vals(&actor0["mlp.fc0.weight"]),
        vals(&agent.actor_params().to_tensors().unwrap()["mlp.fc0.weight"])
    );
    // Update 1: critic only; actor, α and target untouched.
    let actor1 = agent.actor_params().to_tensors().unwrap();
    let alpha1 = agent.alpha().unwrap();
    let m1 = agent.update(&batch).unwrap();
    assert!(m1.actor_loss.is_none() && m1.alpha_loss.is_none() && !m1.target_updated);
    assert_eq!(
        vals(&actor1["mlp.fc0.weight"]),
        vals(&agent.actor_params().to_tensors().unwrap()["mlp.fc0.weight"])
    );
    assert_eq!(alpha1, agent.alpha().unwrap());
    assert_eq!(
        vals(&t1["q1.fc0.weight"]),
        vals(&agent.target_params().to_tensors().unwrap()["q1.fc0.weight"])
    );
    assert_ne!(
        vals(&c1["q1.fc0.weight"]),
        vals(&agent.critic_params().to_tensors().unwrap()["q1.fc0.weight"])
    );
    let m2 = agent.update(&batch).unwrap();
    assert!(m2.actor_loss.is_some() && m2.target_updated);
    assert_eq!(agent.updates(), 3);
}

#[test]
fn non_finite_loss_is_an_error_naming_update_and_quantity() {
    let (sd, ad, b) = (2, 1, 4);
    let mut agent = SacAgent::new(&state_cfg(), AgentObsSpec::State(sd), ad, 4, &DEV).unwrap();
    let (good, _) = state_batch(b, sd, ad, 1);
    agent.update(&good).unwrap();
    let (mut bad, _) = state_batch(b, sd, ad, 2);
    bad.reward = Tensor::from_slice(&[0.0f32, f32::NAN, 0.0, 0.0], (b, 1), &DEV).unwrap();
    let before = agent.critic_params().to_tensors().unwrap();
    match agent.update(&bad) {
        Err(SacError::NonFinite {
            update, quantity, ..
        }) => {
            assert_eq!(update, 1);
            assert_eq!(quantity, "critic_loss");
        }
        other => panic!("expected NonFinite, got {other:?}"),
    }
    let after = agent.critic_params().to_tensors().unwrap();
    for (n, t) in &before {
        assert_eq!(vals(t), vals(&after[n]), "{n} changed by a failed update");
    }
    let msg = agent.update(&bad).unwrap_err().to_string();
    assert!(
        msg.contains("critic_loss") && msg.contains("update 1"),
        "{msg}"
    );
}

#[test]
fn agent_state_round_trip_gives_identical_actions_and_losses() {
    let shape = PixelShape {
        channels: 9,
        height: 24,
        width: 24,
    };
    let cfg = pixel_cfg(tiny_pixel());
    let mut a = SacAgent::new(&cfg, AgentObsSpec::Pixels(shape), 2, 5, &DEV).unwrap();
    for s in 0..3 {
        a.update(&pixel_batch(4, shape, 2, 10 + s)).unwrap();
    }
    let tensors = a.state_tensors().unwrap();
    let meta = a.meta();
    let mut b = SacAgent::new(&cfg, AgentObsSpec::Pixels(shape), 2, 999, &DEV).unwrap();
    let obs: Vec<u8> = (0..shape.len()).map(|i| (i * 13 % 256) as u8).collect();
    assert_ne!(
        a.act(ObsRef::Pixels(&obs), true).unwrap(),
        b.act(ObsRef::Pixels(&obs), true).unwrap()
    );
    b.load_state(&tensors, &meta).unwrap();
    let mut a = {
        // Rebuild `a` from the same state too, so both start from the snapshot.
        let mut c = SacAgent::new(&cfg, AgentObsSpec::Pixels(shape), 2, 5, &DEV).unwrap();
        c.load_state(&tensors, &meta).unwrap();
        c
    };
    assert_eq!(
        a.act(ObsRef::Pixels(&obs), false).unwrap(),
        b.act(ObsRef::Pixels(&obs), false).unwrap()
    );
    assert_eq!(
        a.act(ObsRef::Pixels(&obs), true).unwrap(),
        b.act(ObsRef::Pixels(&obs), true).unwrap()
    );
    let batch = pixel_batch(4, shape, 2, 77);
    for _ in 0..2 {
        assert_eq!(a.update(&batch).unwrap(), b.update(&batch).unwrap());
    }
    // A foreign tensor name is a clear error.
    let mut extra = tensors.clone();
    extra.insert(
        "bogus/x".into(),
        Tensor::zeros(1, candle_core::DType::F32, &DEV).unwrap(),
    );
    assert!(matches!(
        b.load_state(&extra, &meta),
        Err(SacError::ParamMismatch(_))
    ));
    let mut missing = tensors;
    missing.remove("critic/q1.fc0.weight");
    assert!(b.load_state(&missing, &meta).is_err());
}

#[test]
fn standalone_actor_trains_its_own_trunk() {
    use rlatte_sac::actor::Actor;
    use rlatte_sac::AgentObsSpec;
    let group = rlatte_nn::ParamGroup::new(0, &DEV);
    let shape = rlatte_encoder::PixelShape {
        channels: 9,
        height: 24,
        width: 24,
    };
    let actor = Actor::standalone(
        &pixel_cfg(tiny_pixel()),
        AgentObsSpec::Pixels(shape),
        2,
        group.vb(),
    )
    .unwrap();
    let names = group.names();
    assert!(
        names.iter().any(|n| n.starts_with("encoder.trunk.")),
        "{names:?}"
    );
    let batch = pixel_batch(
        2,
        PixelShape {
            channels: 9,
            height: 24,
            width: 24,
        },
        2,
        1,
    );
    let dist = actor.dist(&batch.obs).unwrap();
    let loss =
        (dist.mu().sqr().unwrap().sum_all().unwrap() + dist.log_std().sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    for (n, v) in group.named_vars() {
        if n.ends_with("weight") {
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("{n} got no gradient"));
            assert!(vals(g).iter().any(|x| *x != 0.0), "{n} has a zero gradient");
        }
    }
}

#[test]
fn act_on_the_pool_gives_the_actors_own_action() {
    // `act` runs on a rayon worker; the action must be the one the actor
    // computes on the calling thread (full-size R-LAtte input: the batch-1
    // kernels split the sample across threads).
    let shape = PixelShape {
        channels: 9,
        height: 84,
        width: 84,
    };
    let cfg = pixel_cfg(EncoderConfig::RLatte(RLatteConfig::default()));
    let mut a = SacAgent::new(&cfg, AgentObsSpec::Pixels(shape), 3, 8, &DEV).unwrap();
    let obs: Vec<u8> = (0..shape.len()).map(|i| (i * 29 % 251) as u8).collect();
    let x = Tensor::from_slice(&obs, (1, 9, 84, 84), &DEV).unwrap();
    let here = a.actor().dist(&x).unwrap().mode().unwrap();
    let here: Vec<f32> = here.flatten_all().unwrap().to_vec1().unwrap();
    let pooled = a.act(ObsRef::Pixels(&obs), true).unwrap();
    assert_eq!(pooled.len(), 3);
    assert_eq!(pooled, here);
    // from inside the pool as well
    let nested = rayon::scope(|_| a.act(ObsRef::Pixels(&obs), true).unwrap());
    assert_eq!(nested, here);
}

#[test]
fn each_agent_computes_as_its_config_says_side_by_side() {
    // Two agents with the same seed in one process, one on the fast
    // kernels and one on candle's own ops (`SacConfig::compute`): the same
    // losses up to fp32 rounding, whatever the other agent runs; a third on
    // bf16 convolutions trains too and keeps its choice in its config.
    use rlatte_nn::kernels::Compute;
    let shape = PixelShape {
        channels: 9,
        height: 24,
        width: 24,
    };
    for encoder in [
        tiny_pixel(),
        EncoderConfig::RLatte(RLatteConfig {
            frame_filters: 3,
            num_filters: 4,
            num_layers: 2,
            feature_dim: 6,
            ..RLatteConfig::default()
        }),
    ] {
        let build = |compute: Compute| {
            // small steps: Adam moves each weight by about ±lr whatever the
            // gradient's size, so at lr 1e-3 a rounding-sized gradient can
            // flip a step and the runs drift apart by a few per cent
            let slow = rlatte_nn::AdamConfig {
                lr: 1e-6,
                ..rlatte_nn::AdamConfig::default()
            };
            let cfg = SacConfig {
                compute,
                critic_optimizer: slow,
                actor_optimizer: slow,
                alpha_optimizer: slow,
                ..pixel_cfg(encoder)
            };
            SacAgent::new(&cfg, AgentObsSpec::Pixels(shape), 2, 5, &DEV).unwrap()
        };
        let (mut fast, mut reference, mut bf16) = (
            build(Compute::F32),
            build(Compute::REFERENCE),
            build(Compute::BF16),
        );
        assert_eq!(reference.config().compute, Compute::REFERENCE);
        assert_eq!(bf16.config().compute, Compute::BF16);
        for s in 0..3 {
            let batch = pixel_batch(4, shape, 2, 30 + s);
            let a = fast.update(&batch).unwrap();
            let b = reference.update(&batch).unwrap();
            let c = bf16.update(&batch).unwrap();
            let rel = (a.critic_loss - b.critic_loss).abs() / b.critic_loss.abs().max(1e-3);
            assert!(
                rel < 1e-4,
                "update {s}: fast {} vs reference {}",
                a.critic_loss,
                b.critic_loss
            );
            assert!(c.critic_loss.is_finite(), "bf16 update {s}: {c:?}");
        }
    }
}
