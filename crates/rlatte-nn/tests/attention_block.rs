//! The fused R-LAtte attention block (`rlatte_nn::attention_block`): forward
//! and every gradient against the composed ops (three 1×1 convs,
//! `softmax_product`, `scaled_residual`, each finite-difference checked in its
//! own tests) on random shapes, central finite differences of its own
//! backward, detached inputs and bad shapes.

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rlatte_nn::gradcheck::check_gradients;
use rlatte_nn::kernels::Compute;
use rlatte_nn::{
    attention_block, attention_block_flat, reference_attention_block, AttentionParams,
};

mod common;
use common::{randn, rel_err};

struct Case {
    xf: Var,
    xg: Var,
    p: [Var; 7], // wq, bq, wv, bv, wh, bh, σ
}

fn var(shape: &[usize], scale: f32, rng: &mut rand::rngs::StdRng) -> Var {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| scale * rng.gen_range(-1.0f32..1.0))
        .collect();
    Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
}

fn case(b: usize, c: usize, h: usize, w: usize, rng: &mut rand::rngs::StdRng) -> Case {
    let w4 = [c, c, 1, 1];
    Case {
        xf: var(&[b, c, h, w], 1.5, rng),
        xg: var(&[b, c, h, w], 1.5, rng),
        p: [
            var(&w4, 0.8, rng),
            var(&[c], 0.3, rng),
            var(&w4, 0.8, rng),
            var(&[c], 0.3, rng),
            var(&w4, 0.8, rng),
            var(&[c], 0.3, rng),
            var(&[c], 1.0, rng),
        ],
    }
}

impl Case {
    fn params(&self) -> AttentionParams<'_> {
        let t = |i: usize| self.p[i].as_tensor();
        AttentionParams {
            q: (t(0), t(1)),
            v: (t(2), t(3)),
            h: (t(4), t(5)),
            sigma: t(6),
            compute: Compute::F32,
        }
    }

    fn vars(&self) -> Vec<Var> {
        let mut v = vec![self.xf.clone(), self.xg.clone()];
        v.extend(self.p.iter().cloned());
        v
    }
}

#[test]
fn fused_matches_the_composed_ops_forward_and_gradients() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut shapes = vec![(2, 3, 4, 5), (128, 32, 6, 7), (3, 1, 1, 1)];
    for _ in 0..12 {
        shapes.push((
            rng.gen_range(2..10),
            rng.gen_range(1..20),
            rng.gen_range(1..9),
            rng.gen_range(1..12),
        ));
    }
    for (i, (b, c, h, w)) in shapes.into_iter().enumerate() {
        let k = case(b, c, h, w, &mut rng);
        let r = randn(300 + i as u64, 0f32, 1.0, (b, c, h, w), &Device::Cpu);
        let run = |f: fn(&Tensor, &Tensor, AttentionParams<'_>) -> candle_core::Result<Tensor>| {
            let y = f(k.xf.as_tensor(), k.xg.as_tensor(), k.params()).unwrap();
            let g = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            let grads: Vec<Tensor> = k
                .vars()
                .iter()
                .map(|v| g.get(v.as_tensor()).cloned().expect("gradient"))
                .collect();
            (y, grads)
        };
        let (yf, gf) = run(attention_block);
        let (yr, gr) = run(reference_attention_block);
        let what = format!("({b}, {c}, {h}, {w})");
        assert!(
            rel_err(&yf, &yr) < 1e-5,
            "{what}: forward {}",
            rel_err(&yf, &yr)
        );
        let names = ["x_f", "x_g", "wq", "bq", "wv", "bv", "wh", "bh", "σ"];
        for ((a, e), name) in gf.iter().zip(&gr).zip(names) {
            assert!(rel_err(a, e) < 1e-4, "{what}: d{name} {}", rel_err(a, e));
        }
    }
}

#[test]
fn fused_gradients_match_finite_differences() {
    // f32 only (the op's arithmetic), so a coarse step and a loose bound: a
    // wrong factor or a missing term is an O(1) relative error
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let k = case(2, 3, 2, 3, &mut rng);
    let r = randn(261, 0f32, 1.0, (2, 3, 2, 3), &Device::Cpu);
    let vars = k.vars();
    let rep = check_gradients(
        &vars,
        || {
            attention_block(k.xf.as_tensor(), k.xg.as_tensor(), k.params())?
                .mul(&r)?
                .sum_all()
        },
        1e-2,
        40,
    )
    .unwrap();
    assert!(rep.max_abs_grad > 1e-2, "vacuous: {rep:?}");
    assert!(rep.max_rel_err < 3e-2, "{rep:?}");
}

#[test]
fn detached_inputs_get_no_gradient_and_bad_shapes_are_errors() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let k = case(3, 4, 3, 3, &mut rng);
    let xg = k.xg.as_tensor().detach();
    let y = attention_block(k.xf.as_tensor(), &xg, k.params()).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&xg).is_none());
    assert!(g.get(k.xf.as_tensor()).is_some() && g.get(k.p[6].as_tensor()).is_some());
    let bad = Tensor::zeros((4, 5, 1, 1), candle_core::DType::F32, &Device::Cpu).unwrap();
    let mut p = k.params();
    p.v.0 = &bad;
    let e = attention_block(k.xf.as_tensor(), k.xg.as_tensor(), p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("1×1 conv"), "{e}");
}

#[test]
fn flat_variant_is_the_flattened_block_with_the_same_gradients() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    for (i, (b, c, h, w)) in [(4, 5, 6, 7), (1, 3, 4, 4)].into_iter().enumerate() {
        let k = case(b, c, h, w, &mut rng);
        let r = randn(270 + i as u64, 0f32, 1.0, (b, c * h * w), &Device::Cpu);
        let flat = attention_block_flat(k.xf.as_tensor(), k.xg.as_tensor(), k.params()).unwrap();
        assert_eq!(flat.dims(), [b, c * h * w]);
        let map = attention_block(k.xf.as_tensor(), k.xg.as_tensor(), k.params())
            .unwrap()
            .flatten_from(1)
            .unwrap();
        assert!(rel_err(&flat, &map) <= 1e-7, "forward");
        let ga = (&flat * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (&map * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in k.vars().iter().enumerate() {
            let (x, y) = (
                ga.get(v.as_tensor()).unwrap(),
                gb.get(v.as_tensor()).unwrap(),
            );
            assert!(rel_err(x, y) <= 1e-6, "gradient #{i}: {}", rel_err(x, y));
        }
    }
}
