//! The fast conv path must not change learning: a small pixel-encoder-like
//! network (4 convs as in the `pixel` trunk, then a linear layer) trained for a
//! few Adam steps from the same initial weights gives the same losses with the
//! fast kernels and with candle's reference ops, within float tolerance.
//!
//! The experimental bf16 convolutions (`ConvPrecision::Bf16`) are checked on
//! the same network: the loss still falls, and stays close to fp32's.
//!
//! Each run picks its arithmetic through the `Compute` its convolutions are
//! given, so the comparisons run side by side in one process.

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use rlatte_nn::kernels::{
    adam_step_tensors, bf16_convs_available, conv2d, direct_kernels_available, uses_fast_path,
    AdamStep, Compute, ConvParams, Kernels,
};

struct Net {
    convs: Vec<(Var, Var, ConvParams)>,
    fc: Var,
}

fn init(rng: &mut ChaCha8Rng) -> Vec<Vec<f32>> {
    // conv 9→8 s2, 3 × conv 8→8 s1 (stride/ReLU as in the pixel trunk), fc 8·3·3 → 4
    let shapes = [(8usize, 9usize), (8, 8), (8, 8), (8, 8)];
    let mut out = vec![];
    for (co, ci) in shapes {
        let scale = (2.0 / (ci * 9) as f32).sqrt();
        out.push(
            (0..co * ci * 9)
                .map(|_| rng.gen_range(-1.0f32..1.0) * scale)
                .collect(),
        );
        out.push((0..co).map(|_| rng.gen_range(-0.1f32..0.1)).collect());
    }
    out.push(
        (0..4 * 8 * 9)
            .map(|_| rng.gen_range(-0.1f32..0.1))
            .collect(),
    );
    out
}

fn build(params: &[Vec<f32>], dev: &Device, compute: Compute) -> Net {
    let mut convs = vec![];
    let chans = [(8usize, 9usize), (8, 8), (8, 8), (8, 8)];
    for (i, (co, ci)) in chans.iter().enumerate() {
        let w = Var::from_vec(params[2 * i].clone(), (*co, *ci, 3, 3), dev).unwrap();
        let b = Var::from_vec(params[2 * i + 1].clone(), *co, dev).unwrap();
        let p = ConvParams {
            stride: if i == 0 { 2 } else { 1 },
            padding: 0,
            relu: true,
            input_grad: i > 0,
            compute,
        };
        convs.push((w, b, p));
    }
    let fc = Var::from_vec(params[8].clone(), (4, 8 * 9), dev).unwrap();
    Net { convs, fc }
}

/// Losses of `steps` Adam steps on a fixed batch, regressing to fixed targets.
fn train(
    params: &[Vec<f32>],
    obs: &Tensor,
    target: &Tensor,
    steps: usize,
    compute: Compute,
) -> Vec<f32> {
    let dev = Device::Cpu;
    let net = build(params, &dev, compute);
    let mut vars: Vec<&Var> = net.convs.iter().flat_map(|(w, b, _)| [w, b]).collect();
    vars.push(&net.fc);
    let moments: Vec<(Tensor, Tensor)> = vars
        .iter()
        .map(|v| (v.zeros_like().unwrap(), v.zeros_like().unwrap()))
        .collect();
    let mut losses = vec![];
    for t in 1..=steps {
        let mut h = (obs / 255.0).unwrap();
        for (w, b, p) in &net.convs {
            h = conv2d(&h, w.as_tensor(), Some(b.as_tensor()), *p).unwrap();
        }
        let z = h
            .flatten_from(1)
            .unwrap()
            .matmul(&net.fc.as_tensor().t().unwrap())
            .unwrap();
        let loss = (z - target).unwrap().sqr().unwrap().mean_all().unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        let grads = loss.backward().unwrap();
        let hp = AdamStep {
            lr: 1e-2,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            bias_correction1: 1.0 - 0.9f32.powi(t as i32),
            bias_correction2: 1.0 - 0.999f32.powi(t as i32),
        };
        for (v, (m, s)) in vars.iter().zip(&moments) {
            let g = grads
                .get(v.as_tensor())
                .expect("every parameter gets a gradient");
            assert!(adam_step_tensors(v.as_tensor(), &g.contiguous().unwrap(), m, s, &hp).unwrap());
        }
    }
    losses
}

/// Fixed random weights, observations (0..=255) and regression targets.
fn problem(seed: u64) -> (Vec<Vec<f32>>, Tensor, Tensor) {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let params = init(&mut rng);
    let batch = 5;
    let obs: Vec<f32> = (0..batch * 9 * 19 * 19)
        .map(|_| rng.gen_range(0u8..=255) as f32)
        .collect();
    let obs = Tensor::from_vec(obs, (batch, 9, 19, 19), &dev).unwrap();
    let target = Tensor::from_vec(
        (0..batch * 4)
            .map(|_| rng.gen_range(-1.0f32..1.0))
            .collect::<Vec<_>>(),
        (batch, 4),
        &dev,
    )
    .unwrap();
    (params, obs, target)
}

#[test]
fn bf16_convs_still_learn_and_stay_close_to_fp32() {
    // Several problems: Adam at lr 1e-2 on a tiny net amplifies rounding
    // (its first steps move each weight by about ±lr whatever the gradient's
    // size, so a rounded gradient near zero can flip a step), so one run's
    // later losses are noisy statistics: with bf16 the last loss ends lower
    // than fp32's on some problems and higher on others, and a single
    // problem's third loss was seen 4–5 % off. Per problem only the first two
    // losses are checked; later ones through medians over the problems.
    let mut ratios = Vec::new();
    let mut later: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
    for seed in 40..48 {
        let (params, obs, target) = problem(seed);
        let fp32 = train(&params, &obs, &target, 30, Compute::F32);
        let bf16 = train(&params, &obs, &target, 30, Compute::BF16);
        assert!(
            bf16[29] < 0.5 * bf16[0],
            "seed {seed}: bf16 training stalled: {bf16:?}"
        );
        // the first loss differs by the forward's rounding only, the second
        // follows fp32 closely
        let rel = |i: usize| (bf16[i] - fp32[i]).abs() / fp32[i].abs().max(1e-2);
        for (i, tol) in [(0, 0.005), (1, 0.02)] {
            assert!(
                rel(i) <= tol,
                "seed {seed}, step {i}: bf16 {} vs fp32 {}",
                bf16[i],
                fp32[i]
            );
        }
        later[0].push(rel(2));
        later[1].push(rel(3));
        if bf16_convs_available() {
            // the bf16 kernels really ran: the losses are not fp32's bit for bit
            assert!(bf16.iter().zip(&fp32).any(|(a, b)| a != b), "{bf16:?}");
        } else {
            assert_eq!(bf16, fp32, "without AMX, Bf16 must run the fp32 kernels");
        }
        let tail = |v: &[f32]| v[25..].iter().sum::<f32>() / 5.0;
        ratios.push(tail(&bf16) / tail(&fp32));
    }
    let median = |v: &mut Vec<f32>| {
        v.sort_by(f32::total_cmp);
        0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
    };
    // the third and fourth losses: within 2 % of fp32's on the median problem
    for (i, v) in later.iter_mut().enumerate() {
        let m = median(v);
        assert!(
            m <= 0.02,
            "step {}: median relative difference {m}: {v:?}",
            i + 2
        );
    }
    // bf16 ends about as low as fp32: the median problem's mean loss over
    // the last 5 steps is within 1.5× of fp32's
    let m = median(&mut ratios);
    assert!(m <= 1.5, "bf16 / fp32 final losses: {ratios:?}");
}

#[test]
fn fast_path_leaves_the_first_updates_unchanged() {
    let dev = Device::Cpu;
    let (params, obs, target) = problem(42);
    let w0 = Tensor::from_vec(params[0].clone(), (8, 9, 3, 3), &dev).unwrap();
    let p0 = ConvParams {
        stride: 2,
        padding: 0,
        relu: true,
        input_grad: false,
        compute: Compute::F32,
    };
    let p_ref = ConvParams {
        compute: Compute::REFERENCE,
        ..p0
    };

    assert!(uses_fast_path(&obs, &w0, None, p0));
    assert!(!uses_fast_path(&obs, &w0, None, p_ref));
    let fast = train(&params, &obs, &target, 5, Compute::F32);
    let reference = train(&params, &obs, &target, 5, Compute::REFERENCE);
    // the im2col path (no direct kernels) learns the same too
    let im2col = train(
        &params,
        &obs,
        &target,
        5,
        Compute::F32.with_kernels(Kernels::Im2col),
    );
    // and so do the Winograd convolutions of the three 3×3 stride-1 layers
    let winograd = train(
        &params,
        &obs,
        &target,
        5,
        Compute::F32.with_kernels(Kernels::Winograd),
    );
    if direct_kernels_available() {
        // they really ran: their rounding is not the direct kernels'
        assert_ne!(winograd, fast, "the Winograd layers did not run");
    } else {
        assert_eq!(winograd, im2col, "below AVX2, Winograd runs im2col");
    }

    assert!(
        fast[4] < fast[0],
        "training did not reduce the loss: {fast:?}"
    );
    for (i, ((a, b), c)) in fast.iter().zip(&reference).zip(&im2col).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
            "step {i}: fast {a} vs reference {b}"
        );
        assert!(
            (c - b).abs() <= 1e-4 * b.abs().max(1e-3),
            "step {i}: im2col {c} vs reference {b}"
        );
        let d = winograd[i];
        assert!(
            (d - b).abs() <= 1e-4 * b.abs().max(1e-3),
            "step {i}: winograd {d} vs reference {b}"
        );
    }
}

#[test]
fn compute_choices_round_trip_through_their_names_and_ron_defaults() {
    for k in Kernels::ALL {
        assert_eq!(k.as_str().parse::<Kernels>().unwrap(), k);
        assert_eq!(k.to_string().to_uppercase().parse::<Kernels>().unwrap(), k);
    }
    let err = "turbo".parse::<Kernels>().unwrap_err().to_string();
    assert!(err.contains("turbo") && err.contains("im2col"), "{err}");
    assert_eq!(Compute::default(), Compute::F32);
    assert!(Kernels::Fast.direct() && Kernels::Fast.fast() && !Kernels::Fast.winograd());
    assert!(Kernels::Winograd.direct() && Kernels::Winograd.winograd());
    assert!(!Kernels::Im2col.winograd() && !Kernels::Reference.winograd());
    assert!(!Kernels::Im2col.direct() && Kernels::Im2col.fast());
    assert!(!Kernels::Reference.direct() && !Kernels::Reference.fast());
}

#[test]
fn conv_precision_names_round_trip() {
    use rlatte_nn::kernels::ConvPrecision;
    for p in ConvPrecision::ALL {
        assert_eq!(p.as_str().parse::<ConvPrecision>().unwrap(), p);
        assert_eq!(
            p.to_string()
                .to_uppercase()
                .parse::<ConvPrecision>()
                .unwrap(),
            p
        );
    }
    let err = "fp16".parse::<ConvPrecision>().unwrap_err().to_string();
    assert!(err.contains("fp16") && err.contains("bf16"), "{err}");
}
