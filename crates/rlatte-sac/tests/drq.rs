//! DrQ's regularisation (K target copies, M critic copies): one copy of each
//! is plain SAC bit for bit; K = M = 2 against a hand computation in f64 from
//! the agent's own weights; `make_batch`'s independent shifts; how `update`
//! draws its noise and checks the batch; resuming a DrQ agent; the
//! validation of `copies`; `SacConfig::drq` and old config files.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rlatte_encoder::{EncoderConfig, PixelEncoderConfig};
use rlatte_envs::PixelShape;
use rlatte_nn::squashed_gaussian::standard_normal;
use rlatte_sac::augment::shift_with_offsets;
use rlatte_sac::config::AugmentedCopies;
use rlatte_sac::{
    AgentObsSpec, Augmentation, Batch, BatchShape, ObservationConfig, PixelObservationConfig,
    SacAgent, SacConfig, SacError, SampleBuffers,
};

const DEV: Device = Device::Cpu;
const AD: usize = 2;
const B: usize = 3;
/// Two RGB frames of 11×11: the first conv (3×3, stride 2) gives 5×5, the
/// second (3×3, stride 1) 3×3.
const SHAPE: PixelShape = PixelShape {
    channels: 6,
    height: 11,
    width: 11,
};

fn vals(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|x| x.to_bits())
        .collect()
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
        "{what}: candle {a} vs hand {b}"
    );
}

fn copies(target: usize, critic: usize) -> AugmentedCopies {
    AugmentedCopies { target, critic }
}

fn tiny_cfg(copies: AugmentedCopies, augmentation: Augmentation) -> SacConfig {
    SacConfig {
        observation: ObservationConfig::Pixels(PixelObservationConfig {
            encoder: EncoderConfig::Pixel(PixelEncoderConfig {
                num_filters: 3,
                num_layers: 2,
                feature_dim: 4,
                tanh: true,
            }),
            augmentation,
        }),
        hidden_dims: vec![8],
        batch_size: B,
        copies,
        ..SacConfig::default()
    }
}

fn agent(cfg: &SacConfig, seed: u64) -> SacAgent {
    SacAgent::new(cfg, AgentObsSpec::Pixels(SHAPE), AD, seed, &DEV).unwrap()
}

/// Random raw pixels `[b, C, H, W]` as u8 (what `make_batch` gives) and as f64 0..=255.
fn pixels(rng: &mut ChaCha8Rng, b: usize) -> (Tensor, Vec<f64>) {
    let v: Vec<u8> = (0..b * SHAPE.len()).map(|_| rng.gen()).collect();
    let t = Tensor::from_slice(&v, (b, SHAPE.channels, SHAPE.height, SHAPE.width), &DEV).unwrap();
    (t, v.iter().map(|&x| x as f64).collect())
}

/// A batch with `m` distinct observation copies and `k` distinct
/// next-observation copies (built by hand: no augmentation involved), and
/// the host values of every copy.
struct HandBatch {
    batch: Batch,
    obs: Vec<Vec<f64>>,
    next: Vec<Vec<f64>>,
    action: Vec<f64>,
    reward: Vec<f64>,
    not_term: Vec<f64>,
}

fn hand_batch(k: usize, m: usize, seed: u64) -> HandBatch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (obs_t, obs): (Vec<Tensor>, Vec<Vec<f64>>) = (0..m).map(|_| pixels(&mut rng, B)).unzip();
    let (next_t, next): (Vec<Tensor>, Vec<Vec<f64>>) = (0..k).map(|_| pixels(&mut rng, B)).unzip();
    let action: Vec<f32> = (0..B * AD).map(|_| rng.gen_range(-0.9..0.9)).collect();
    let reward: Vec<f32> = (0..B).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let not_term: Vec<f32> = (0..B).map(|i| if i == 1 { 0.0 } else { 1.0 }).collect();
    let col = |x: &[f32], c: usize| Tensor::from_slice(x, (B, c), &DEV).unwrap();
    let f = |x: &[f32]| x.iter().map(|&y| y as f64).collect::<Vec<f64>>();
    HandBatch {
        batch: Batch {
            obs: obs_t[0].clone(),
            next_obs: next_t[0].clone(),
            action: col(&action, AD),
            reward: col(&reward, 1),
            not_terminated: col(&not_term, 1),
            obs_extra: obs_t[1..].to_vec(),
            next_obs_extra: next_t[1..].to_vec(),
        },
        obs,
        next,
        action: f(&action),
        reward: f(&reward),
        not_term: f(&not_term),
    }
}

/// A parameter group's tensors as f64 values with their dims.
struct Params(BTreeMap<String, (Vec<usize>, Vec<f64>)>);

impl Params {
    fn of(tensors: BTreeMap<String, Tensor>) -> Self {
        Params(
            tensors
                .into_iter()
                .map(|(n, t)| (n, (t.dims().to_vec(), vals(&t))))
                .collect(),
        )
    }

    fn get(&self, name: &str) -> &(Vec<usize>, Vec<f64>) {
        self.0
            .get(name)
            .unwrap_or_else(|| panic!("no parameter {name} in {:?}", self.0.keys()))
    }

    fn has(&self, name: &str) -> bool {
        self.0.contains_key(name)
    }
}

/// The pixel trunk by hand: `x` is one sample `[C, H, W]` of raw 0..=255
/// values, scaled by 1/255; every conv is 3×3, unpadded, stride 2 first then
/// 1, with ReLU; the last map is flattened channel-major.
fn trunk(p: &Params, x: &[f64]) -> Vec<f64> {
    let (mut c, mut h, mut w) = (SHAPE.channels, SHAPE.height, SHAPE.width);
    let mut map: Vec<f64> = x.iter().map(|v| v / 255.0).collect();
    let mut i = 0;
    while p.has(&format!("encoder.trunk.convs.{i}.weight")) {
        let (wd, wt) = p.get(&format!("encoder.trunk.convs.{i}.weight"));
        let (_, bias) = p.get(&format!("encoder.trunk.convs.{i}.bias"));
        let (co, ci, k) = (wd[0], wd[1], wd[2]);
        assert_eq!((ci, k, wd[3]), (c, 3, 3));
        let s = if i == 0 { 2 } else { 1 };
        let (oh, ow) = ((h - k) / s + 1, (w - k) / s + 1);
        let mut out = vec![0.0; co * oh * ow];
        for o in 0..co {
            for y in 0..oh {
                for xx in 0..ow {
                    let mut acc = bias[o];
                    for cc in 0..ci {
                        for ky in 0..k {
                            for kx in 0..k {
                                acc += wt[((o * ci + cc) * k + ky) * k + kx]
                                    * map[(cc * h + y * s + ky) * w + xx * s + kx];
                            }
                        }
                    }
                    out[(o * oh + y) * ow + xx] = acc.max(0.0);
                }
            }
        }
        (map, c, h, w) = (out, co, oh, ow);
        i += 1;
    }
    assert_eq!(i, 2, "the tiny encoder has two convs");
    map
}

/// The head by hand: Linear → LayerNorm (biased variance, eps 1e-5) → tanh.
fn head(p: &Params, t: &[f64]) -> Vec<f64> {
    let (wd, w) = p.get("encoder.head.fc.weight");
    let (_, b) = p.get("encoder.head.fc.bias");
    let (out, inp) = (wd[0], wd[1]);
    assert_eq!(inp, t.len());
    let y: Vec<f64> = (0..out)
        .map(|o| b[o] + (0..inp).map(|j| w[o * inp + j] * t[j]).sum::<f64>())
        .collect();
    let mean = y.iter().sum::<f64>() / out as f64;
    let var = y.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / out as f64;
    let (_, g) = p.get("encoder.head.ln.weight");
    let (_, beta) = p.get("encoder.head.ln.bias");
    (0..out)
        .map(|o| ((y[o] - mean) / (var + 1e-5).sqrt() * g[o] + beta[o]).tanh())
        .collect()
}

/// An MLP by hand: `prefix.fc{i}.weight [out, in]`, `.bias`, ReLU between layers.
fn mlp(p: &Params, prefix: &str, x: &[f64]) -> Vec<f64> {
    let mut h = x.to_vec();
    let mut i = 0;
    while p.has(&format!("{prefix}.fc{i}.weight")) {
        let (wd, w) = p.get(&format!("{prefix}.fc{i}.weight"));
        let (_, b) = p.get(&format!("{prefix}.fc{i}.bias"));
        let (out, inp) = (wd[0], wd[1]);
        assert_eq!(inp, h.len());
        let mut y: Vec<f64> = (0..out)
            .map(|o| b[o] + (0..inp).map(|j| w[o * inp + j] * h[j]).sum::<f64>())
            .collect();
        if p.has(&format!("{prefix}.fc{}.weight", i + 1)) {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        h = y;
        i += 1;
    }
    h
}

/// The squashed-Gaussian sample by hand: log σ rescaled into [−10, 2],
/// a = tanh(μ + σ ε), log π with the 1e-6 of the tanh correction.
fn policy(actor: &Params, features: &[f64], eps: &[f64]) -> (Vec<f64>, f64) {
    let out = mlp(actor, "mlp", features);
    let a_dim = out.len() / 2;
    let mut a = vec![0.0; a_dim];
    let mut logp = 0.0;
    for i in 0..a_dim {
        let log_std = -10.0 + 0.5 * 12.0 * (out[a_dim + i].tanh() + 1.0);
        a[i] = (out[i] + log_std.exp() * eps[i]).tanh();
        logp += -0.5 * eps[i] * eps[i] - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
        logp -= (1.0 - a[i] * a[i] + 1e-6).ln();
    }
    (a, logp)
}

fn q(p: &Params, which: &str, features: &[f64], a: &[f64]) -> f64 {
    let x: Vec<f64> = features.iter().chain(a).copied().collect();
    mlp(p, which, &x)[0]
}

fn sample(x: &[f64], i: usize) -> &[f64] {
    &x[i * SHAPE.len()..(i + 1) * SHAPE.len()]
}

fn noises(n: usize, seed: u64) -> Vec<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| standard_normal(&[B, AD], &DEV, &mut rng).unwrap())
        .collect()
}

/// Today's SAC critic loss and target, composed from the agent's public
/// networks with the ops of the single-copy formula.
fn plain_sac_critic(agent: &SacAgent, batch: &Batch, noise: &Tensor) -> (Tensor, Tensor) {
    let log_alpha = agent.alpha_params().get("log_alpha").unwrap();
    let alpha = log_alpha.as_tensor().exp().unwrap().detach();
    let trunk_next = agent
        .critic()
        .encoder()
        .trunk(&batch.next_obs)
        .unwrap()
        .detach();
    let next = agent
        .actor()
        .dist_from_trunk(&trunk_next)
        .unwrap()
        .sample_with_noise(noise)
        .unwrap();
    let (tq1, tq2) = agent
        .target_critic()
        .q(&batch.next_obs, &next.action.detach())
        .unwrap();
    let tv = (tq1.minimum(&tq2).unwrap() - next.log_prob.broadcast_mul(&alpha).unwrap()).unwrap();
    let discounted = (batch.not_terminated.mul(&tv).unwrap() * 0.99).unwrap();
    let y = (&batch.reward + discounted).unwrap().detach();
    let (q1, q2) = agent.critic().q(&batch.obs, &batch.action).unwrap();
    let mse = |q: &Tensor| (q - &y).unwrap().sqr().unwrap().mean_all().unwrap();
    ((mse(&q1) + mse(&q2)).unwrap(), y)
}

/// Today's SAC actor loss from the same public networks.
fn plain_sac_actor_loss(agent: &SacAgent, obs: &Tensor, noise: &Tensor) -> Tensor {
    let trunk = agent.trunk(obs).unwrap().detach();
    let alpha = agent.alpha_params().get("log_alpha").unwrap();
    let alpha = alpha.as_tensor().exp().unwrap().detach();
    let pi = agent
        .actor()
        .dist_from_trunk(&trunk)
        .unwrap()
        .sample_with_noise(noise)
        .unwrap();
    let (q1, q2) = agent.critic().q_from_trunk(&trunk, &pi.action).unwrap();
    (pi.log_prob.broadcast_mul(&alpha).unwrap() - q1.minimum(&q2).unwrap())
        .unwrap()
        .mean_all()
        .unwrap()
}

/// Host buffers as the replay samples them, `b` transitions of random frames.
fn sample_buffers(b: usize, seed: u64) -> SampleBuffers {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = b * SHAPE.len();
    SampleBuffers {
        batch: b,
        obs_pixels: (0..n).map(|_| rng.gen()).collect(),
        next_pixels: (0..n).map(|_| rng.gen()).collect(),
        action: (0..b * AD).map(|_| rng.gen_range(-1.0..1.0)).collect(),
        reward: (0..b).map(|_| rng.gen_range(0.0..1.0)).collect(),
        not_terminated: vec![1.0; b],
        truncated: vec![0.0; b],
        positions: (0..b).collect(),
        ..SampleBuffers::default()
    }
}

#[test]
fn one_copy_of_each_is_plain_sac_bit_for_bit() {
    let cfg = tiny_cfg(copies(1, 1), Augmentation::None);
    // A config file written before `copies` existed builds the plain agent.
    let old: SacConfig = ron::from_str(
        "(observation: Pixels((encoder: Pixel((num_filters: 3, num_layers: 2, \
         feature_dim: 4, tanh: true)), augmentation: None)), hidden_dims: [8], batch_size: 3)",
    )
    .unwrap();
    assert_eq!(old.copies, AugmentedCopies::default());
    assert_eq!(old, cfg);
    let mut one = agent(&cfg, 21);
    let mut plain = agent(&old, 21);

    // Updates from sampled buffers: no extra copies, identical metrics.
    let buffers = sample_buffers(B, 4);
    for _ in 0..3 {
        let (b1, b2) = (
            one.make_batch(&buffers).unwrap(),
            plain.make_batch(&buffers).unwrap(),
        );
        assert!(b1.obs_extra.is_empty() && b1.next_obs_extra.is_empty());
        // `augmentation: None`: the batch is the stored frames.
        let stored: Vec<u8> = b1.obs.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(stored, buffers.obs_pixels);
        assert_eq!(one.update(&b1).unwrap(), plain.update(&b2).unwrap());
    }

    // On a fixed batch: the loss, target and actor loss of today's formula.
    let h = hand_batch(1, 1, 8);
    let noise = noises(2, 5);
    let ct = one.critic_terms(&h.batch, &noise[..1]).unwrap();
    let (loss, y) = plain_sac_critic(&one, &h.batch, &noise[0]);
    assert_eq!(bits(&ct.loss), bits(&loss), "critic loss");
    assert_eq!(bits(&ct.target), bits(&y), "target");
    let ct_plain = plain.critic_terms(&h.batch, &noise[..1]).unwrap();
    assert_eq!(bits(&ct.loss), bits(&ct_plain.loss));
    assert_eq!(bits(&ct.q1), bits(&ct_plain.q1));
    let at = one.actor_terms(&ct.trunk_obs, &noise[1]).unwrap();
    let want = plain_sac_actor_loss(&one, &h.batch.obs, &noise[1]);
    assert_eq!(bits(&at.actor_loss), bits(&want), "actor loss");
}

#[test]
fn duplicated_copies_give_the_single_copy_target_and_twice_its_loss() {
    // With every copy the same observation and the same noise, the mean of
    // the targets is that target and the sum over copies doubles the loss.
    let a = agent(&tiny_cfg(copies(2, 2), Augmentation::Shift { pad: 1 }), 3);
    let h = hand_batch(1, 1, 2);
    let noise = noises(1, 1);
    let single = a.critic_terms(&h.batch, &noise).unwrap();
    let dup = Batch {
        obs_extra: vec![h.batch.obs.clone()],
        next_obs_extra: vec![h.batch.next_obs.clone()],
        ..h.batch.clone()
    };
    let both = [noise[0].clone(), noise[0].clone()];
    let ct = a.critic_terms(&dup, &both).unwrap();
    assert_eq!(bits(&ct.target), bits(&single.target));
    assert_eq!(bits(&ct.q1), bits(&single.q1));
    assert_eq!(bits(&ct.q2), bits(&single.q2));
    assert_eq!(
        bits(&ct.loss),
        bits(&(single.loss.clone() * 2.0).unwrap()),
        "loss of two identical critic copies"
    );
}

#[test]
fn two_target_and_two_critic_copies_match_a_hand_computation() {
    let cfg = tiny_cfg(copies(2, 2), Augmentation::Shift { pad: 1 });
    let mut agent = agent(&cfg, 7);
    // A few updates so that biases and LayerNorm move, target != critic and α != 0.1.
    for s in 0..3 {
        agent.update(&hand_batch(2, 2, 100 + s).batch).unwrap();
    }
    let alpha = agent.alpha().unwrap() as f64;
    assert!((alpha - 0.1).abs() > 1e-6, "α should have moved");
    let critic = Params::of(agent.critic_params().to_tensors().unwrap());
    let target = Params::of(agent.target_params().to_tensors().unwrap());
    let actor = Params::of(agent.actor_params().to_tensors().unwrap());
    assert_ne!(
        critic.get("encoder.trunk.convs.0.bias").1,
        target.get("encoder.trunk.convs.0.bias").1
    );
    assert!(critic
        .get("encoder.trunk.convs.1.bias")
        .1
        .iter()
        .any(|b| *b != 0.0));

    let h = hand_batch(2, 2, 1);
    let noise = noises(2, 9);
    let eps: Vec<Vec<f64>> = noise.iter().map(vals).collect();
    let ct = agent.critic_terms(&h.batch, &noise).unwrap();

    // y_j per sample and copy, then their mean.
    let target_copy = |i: usize, j: usize| {
        let s2 = sample(&h.next[j], i);
        let feat_pi = head(&actor, &trunk(&critic, s2));
        let (a2, logp2) = policy(&actor, &feat_pi, &eps[j][i * AD..(i + 1) * AD]);
        let feat_t = head(&target, &trunk(&target, s2));
        let v = q(&target, "q1", &feat_t, &a2).min(q(&target, "q2", &feat_t, &a2)) - alpha * logp2;
        h.reward[i] + 0.99 * h.not_term[i] * v
    };
    let y_copies: Vec<[f64; 2]> = (0..B)
        .map(|i| [target_copy(i, 0), target_copy(i, 1)])
        .collect();
    let y: Vec<f64> = y_copies.iter().map(|c| 0.5 * (c[0] + c[1])).collect();
    let got_y = vals(&ct.target);
    assert_eq!(got_y.len(), B);
    for (got, want) in got_y.iter().zip(&y) {
        close(*got, *want, "target y");
    }
    assert!(
        y_copies.iter().any(|c| (c[0] - c[1]).abs() > 1e-3),
        "the two target copies should differ: {y_copies:?}"
    );

    // Σ over the critic copies of MSE(Q1, y) + MSE(Q2, y).
    let mut loss = 0.0;
    let mut per_copy = [0.0; 2];
    for (c, obs) in h.obs.iter().enumerate() {
        for (i, yi) in y.iter().enumerate() {
            let feat = head(&critic, &trunk(&critic, sample(obs, i)));
            let a = &h.action[i * AD..(i + 1) * AD];
            let (q1, q2) = (q(&critic, "q1", &feat, a), q(&critic, "q2", &feat, a));
            if c == 0 {
                close(vals(&ct.q1)[i], q1, "Q1 of the first copy");
                close(vals(&ct.q2)[i], q2, "Q2 of the first copy");
            }
            per_copy[c] += ((q1 - yi).powi(2) + (q2 - yi).powi(2)) / B as f64;
        }
        loss += per_copy[c];
    }
    assert!((per_copy[0] - per_copy[1]).abs() > 1e-4 * per_copy[0].abs());
    close(vals(&ct.loss)[0], loss, "critic loss");
    // trunk_obs is the first copy's.
    let t0 = trunk(&critic, sample(&h.obs[0], 0));
    let got = vals(&ct.trunk_obs.get(0).unwrap());
    assert_eq!(got.len(), t0.len());
    for (g, w) in got.iter().zip(&t0) {
        close(*g, *w, "trunk of the first copy");
    }
}

#[test]
fn update_draws_one_noise_per_target_copy_then_the_actors() {
    // One copy of each draws as plain SAC did (the next action's noise, then
    // the actor's); K copies draw K next-action noises first. The critic's
    // lr is 0 so that the actor's trunk after the critic step is the one
    // before it, where the expected losses are computed.
    for (c, aug) in [
        (copies(1, 1), Augmentation::None),
        (copies(2, 2), Augmentation::Shift { pad: 1 }),
        (copies(3, 1), Augmentation::Shift { pad: 1 }),
    ] {
        let mut cfg = tiny_cfg(c, aug);
        cfg.critic_optimizer.lr = 0.0;
        let mut a = agent(&cfg, 12);
        let h = hand_batch(c.target, c.critic, 6);
        let mut rng = a.meta().noise_rng.restore();
        let drawn: Vec<Tensor> = (0..=c.target)
            .map(|_| standard_normal(&[B, AD], &DEV, &mut rng).unwrap())
            .collect();
        let ct = a.critic_terms(&h.batch, &drawn[..c.target]).unwrap();
        let actor_loss = plain_sac_actor_loss(&a, &h.batch.obs, &drawn[c.target]);
        let m = a.update(&h.batch).unwrap();
        assert_eq!(m.critic_loss.to_bits(), bits(&ct.loss)[0], "{c:?}");
        assert_eq!(
            m.target_q_mean,
            vals(&ct.target.mean_all().unwrap())[0] as f32,
            "{c:?}"
        );
        assert_eq!(
            m.actor_loss.unwrap().to_bits(),
            bits(&actor_loss)[0],
            "{c:?}"
        );
    }
}

#[test]
fn batches_must_hold_the_configured_copies() {
    let mut a = agent(&tiny_cfg(copies(2, 3), Augmentation::Shift { pad: 1 }), 1);
    let h = hand_batch(2, 3, 1);
    let n = noises(3, 2);
    // one noise per next-observation copy, no more, no less
    for k in [1, 3] {
        match a.critic_terms(&h.batch, &n[..k]) {
            Err(SacError::Input(m)) => assert!(m.contains("noise"), "{m}"),
            other => panic!("expected an input error, got {other:?}"),
        }
    }
    assert!(a.critic_terms(&h.batch, &n[..2]).is_ok());
    // a copy of another shape
    let mut odd = h.batch.clone();
    odd.obs_extra[1] = odd.obs.narrow(0, 0, 2).unwrap();
    match a.critic_terms(&odd, &n[..2]) {
        Err(SacError::Input(m)) => assert!(m.contains("obs_extra[1]"), "{m}"),
        other => panic!("expected an input error, got {other:?}"),
    }
    // `update` wants exactly the configured copies
    for (k, m) in [(1, 1), (2, 2), (3, 3), (1, 3)] {
        let wrong = hand_batch(k, m, 3).batch;
        match a.update(&wrong) {
            Err(SacError::Input(msg)) => {
                assert!(msg.contains("copies.critic = 3"), "{msg}");
                assert!(msg.contains("copies.target = 2"), "{msg}");
            }
            other => panic!("expected an input error for K={k} M={m}, got {other:?}"),
        }
    }
    assert_eq!(a.updates(), 0);
    a.update(&h.batch).unwrap();
    assert_eq!(a.updates(), 1);
}

/// The (dy, dx) in `0..=2·pad`² whose shift of `stored` (one sample) gives `copy`.
fn find_shift(stored: &[u8], copy: &[u8], pad: usize) -> Option<(usize, usize)> {
    let one = BatchShape::new(1, SHAPE);
    let mut out = Vec::new();
    let mut found = None;
    for dy in 0..=2 * pad {
        for dx in 0..=2 * pad {
            shift_with_offsets(stored, one, pad, &[(dy, dx)], &mut out).unwrap();
            if out == copy {
                assert!(found.is_none(), "two shifts give the same image");
                found = Some((dy, dx));
            }
        }
    }
    found
}

#[test]
fn make_batch_shifts_every_copy_independently() {
    let pad = 4;
    let shift = Augmentation::Shift { pad };
    let mut drq = agent(&tiny_cfg(copies(2, 2), shift), 5);
    let mut plain = agent(&tiny_cfg(copies(1, 1), shift), 5);
    let b = 16;
    let buffers = sample_buffers(b, 3);
    let batch = drq.make_batch(&buffers).unwrap();
    assert_eq!((batch.obs_extra.len(), batch.next_obs_extra.len()), (1, 1));
    let host = |t: &Tensor| -> Vec<u8> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let n = SHAPE.len();
    for (stored, copies) in [
        (&buffers.obs_pixels, [&batch.obs, &batch.obs_extra[0]]),
        (
            &buffers.next_pixels,
            [&batch.next_obs, &batch.next_obs_extra[0]],
        ),
    ] {
        let (c0, c1) = (host(copies[0]), host(copies[1]));
        let mut same = 0;
        let mut offsets = Vec::new();
        for i in 0..b {
            let src = &stored[i * n..(i + 1) * n];
            let o0 = find_shift(src, &c0[i * n..(i + 1) * n], pad)
                .unwrap_or_else(|| panic!("copy 0 of sample {i} is no shift of the stored frames"));
            let o1 = find_shift(src, &c1[i * n..(i + 1) * n], pad)
                .unwrap_or_else(|| panic!("copy 1 of sample {i} is no shift of the stored frames"));
            same += usize::from(o0 == o1);
            offsets.push(o0);
        }
        // 81 possible shifts: two independent copies rarely coincide.
        assert!(same <= 2, "{same} of {b} samples got the same shift twice");
        offsets.sort_unstable();
        offsets.dedup();
        assert!(
            offsets.len() > b / 2,
            "samples share their shifts: {offsets:?}"
        );
    }
    // The first copies are drawn first: exactly the plain agent's batch.
    let p = plain.make_batch(&buffers).unwrap();
    assert!(p.obs_extra.is_empty() && p.next_obs_extra.is_empty());
    assert_eq!(host(&p.obs), host(&batch.obs));
    assert_eq!(host(&p.next_obs), host(&batch.next_obs));
}

#[test]
fn a_resumed_drq_agent_continues_exactly() {
    let cfg = tiny_cfg(copies(2, 2), Augmentation::Shift { pad: 2 });
    let buffers = sample_buffers(B, 11);
    let mut a = agent(&cfg, 9);
    for _ in 0..3 {
        let batch = a.make_batch(&buffers).unwrap();
        a.update(&batch).unwrap();
    }
    let (tensors, meta) = (a.state_tensors().unwrap(), a.meta());
    let mut b = agent(&cfg, 1234);
    b.load_state(&tensors, &meta).unwrap();
    for _ in 0..3 {
        let (ba, bb) = (
            a.make_batch(&buffers).unwrap(),
            b.make_batch(&buffers).unwrap(),
        );
        for (x, y) in ba.obs_copies().zip(bb.obs_copies()) {
            assert_eq!(vals(x), vals(y));
        }
        for (x, y) in ba.next_obs_copies().zip(bb.next_obs_copies()) {
            assert_eq!(vals(x), vals(y));
        }
        assert_eq!(a.update(&ba).unwrap(), b.update(&bb).unwrap());
    }
}

fn config_error(cfg: &SacConfig) -> String {
    match cfg.validate() {
        Err(SacError::Config(m)) => m,
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn copies_are_validated() {
    let shift = Augmentation::Shift { pad: 4 };
    for (c, field) in [
        (copies(0, 1), "copies.target"),
        (copies(1, 0), "copies.critic"),
        (copies(9, 2), "copies.target"),
        (copies(2, 9), "copies.critic"),
    ] {
        let m = config_error(&tiny_cfg(c, shift));
        assert!(m.contains(field) && m.contains("1..=8"), "{c:?}: {m}");
    }
    for c in [copies(8, 8), copies(1, 1), copies(2, 1), copies(1, 2)] {
        tiny_cfg(c, shift).validate().unwrap();
    }
    tiny_cfg(copies(2, 2), Augmentation::Crop { size: 9 })
        .validate()
        .unwrap();
    // more than one copy without a random augmentation
    for (c, field) in [
        (copies(2, 1), "copies.target = 2"),
        (copies(1, 2), "copies.critic = 2"),
    ] {
        let m = config_error(&tiny_cfg(c, Augmentation::None));
        assert!(
            m.contains("copies > 1 need a random augmentation")
                && m.contains("`augmentation: None`")
                && m.contains(field),
            "{m}"
        );
        let m = config_error(&tiny_cfg(c, Augmentation::Shift { pad: 0 }));
        assert!(m.contains("Shift(pad: 0)") && m.contains(field), "{m}");
        let state = SacConfig {
            copies: c,
            ..SacConfig::state()
        };
        let m = config_error(&state);
        assert!(m.contains("observation: State") && m.contains(field), "{m}");
        // the agent refuses them too
        let e = SacAgent::new(&state, AgentObsSpec::State(3), 1, 0, &DEV).unwrap_err();
        assert!(e.to_string().contains("copies"), "{e}");
    }
    SacConfig::state().validate().unwrap();
    // a crop of the whole frame is no random augmentation either
    let full = tiny_cfg(copies(2, 2), Augmentation::Crop { size: 11 });
    full.validate().unwrap();
    match SacAgent::new(&full, AgentObsSpec::Pixels(SHAPE), AD, 0, &DEV) {
        Err(SacError::Config(m)) => assert!(m.contains("Crop(size: 11)"), "{m}"),
        other => panic!("expected a config error, got {other:?}"),
    }
    SacAgent::new(
        &tiny_cfg(copies(1, 1), Augmentation::Crop { size: 11 }),
        AgentObsSpec::Pixels(SHAPE),
        AD,
        0,
        &DEV,
    )
    .unwrap();
}

#[test]
fn drq_preset_has_drqs_constants_and_survives_ron() {
    let d = SacConfig::drq();
    d.validate().unwrap();
    assert_eq!(d.copies, copies(2, 2));
    assert_eq!(
        d.observation,
        ObservationConfig::Pixels(PixelObservationConfig {
            encoder: EncoderConfig::Pixel(PixelEncoderConfig {
                num_filters: 32,
                num_layers: 4,
                feature_dim: 50,
                tanh: true,
            }),
            augmentation: Augmentation::Shift { pad: 4 },
        })
    );
    assert_eq!(d.hidden_dims, vec![1024, 1024]);
    for opt in [d.actor_optimizer, d.critic_optimizer, d.alpha_optimizer] {
        assert_eq!((opt.lr, opt.beta1, opt.beta2), (1e-3, 0.9, 0.999));
    }
    assert_eq!((d.init_temperature, d.discount), (0.1, 0.99));
    assert_eq!((d.critic_tau, d.encoder_tau), (0.01, 0.05));
    assert_eq!((d.actor_update_every, d.target_update_every), (2, 2));
    assert_eq!(d.batch_size, 128);
    // plain SAC's defaults are untouched
    assert_eq!(SacConfig::default().copies, AugmentedCopies::default());
    assert!(AugmentedCopies::default().is_single());

    let text = ron::ser::to_string(&d).unwrap();
    assert!(text.contains("copies:(target:2,critic:2)"), "{text}");
    assert_eq!(ron::from_str::<SacConfig>(&text).unwrap(), d);
    // a partial `copies` takes the other count from the default
    let partial: SacConfig = ron::from_str("(copies: (target: 2))").unwrap();
    assert_eq!(partial.copies, copies(2, 1));
    // an old file without `copies` is plain SAC
    let old: SacConfig = ron::from_str("(discount: 0.98, batch_size: 64)").unwrap();
    assert_eq!(old.copies, AugmentedCopies::default());
    assert!(ron::from_str::<SacConfig>("(copies: (target: 2, k: 1))").is_err());
}
