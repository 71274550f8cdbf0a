//! `kernels::conv_chain` / `forward_chain`: a run of convolutions as one op
//! gives the same output and the same gradients (input, every weight and
//! bias) as the layers applied one by one, in fp32 and bf16, from f32 and
//! raw u8 inputs, flattened or not, at batch 1 and odd batches; falls back
//! to the composed layers off the fast path; central finite differences of
//! its backward (f32, coarse step).

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rlatte_nn::gradcheck::check_gradients;
use rlatte_nn::kernels::{conv2d, conv_chain, ChainLayer, Compute, ConvParams};

mod common;
use common::{randn, rel_err};

/// One layer: (c_out, k, stride, relu).
type Spec = (usize, usize, usize, bool);

struct Net {
    ws: Vec<Var>,
    bs: Vec<Var>,
    params: Vec<ConvParams>,
}

fn net(
    c_in: usize,
    specs: &[Spec],
    input_grad: bool,
    dtype: DType,
    seed: u64,
    compute: Compute,
) -> Net {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut c = c_in;
    let (mut ws, mut bs, mut params) = (vec![], vec![], vec![]);
    for (i, &(co, k, stride, relu)) in specs.iter().enumerate() {
        let scale = 1.0 / ((c * k * k) as f32).sqrt();
        let w: Vec<f32> = (0..co * c * k * k)
            .map(|_| scale * rng.gen_range(-1.5f32..1.5))
            .collect();
        let b: Vec<f32> = (0..co).map(|_| rng.gen_range(-0.1f32..0.1)).collect();
        let t = |v: Vec<f32>, s: &[usize]| {
            Var::from_tensor(
                &Tensor::from_vec(v, s, &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap(),
            )
            .unwrap()
        };
        ws.push(t(w, &[co, c, k, k]));
        bs.push(t(b, &[co]));
        params.push(ConvParams {
            stride,
            padding: 0,
            relu,
            input_grad: i > 0 || input_grad,
            compute,
        });
        c = co;
    }
    Net { ws, bs, params }
}

impl Net {
    fn layers(&self) -> Vec<ChainLayer<'_>> {
        (0..self.ws.len())
            .map(|i| ChainLayer {
                weight: self.ws[i].as_tensor(),
                bias: self.bs[i].as_tensor(),
                params: self.params[i],
            })
            .collect()
    }

    fn composed(&self, x: &Tensor) -> Tensor {
        let mut y = x.clone();
        for (i, p) in self.params.iter().enumerate() {
            y = conv2d(&y, self.ws[i].as_tensor(), Some(self.bs[i].as_tensor()), *p).unwrap();
        }
        y
    }

    fn vars(&self) -> Vec<&Var> {
        self.ws.iter().chain(&self.bs).collect()
    }
}

/// Output and gradients (x, then every weight and bias) of `sum(f(x) ⊙ r)`.
fn outputs(
    x: &Var,
    as_u8: Option<&Tensor>,
    n: &Net,
    chain: bool,
    flat: bool,
) -> Vec<Option<Tensor>> {
    let input = as_u8.cloned().unwrap_or_else(|| x.as_tensor().clone());
    let y = if chain {
        conv_chain(&input, &n.layers(), flat).unwrap()
    } else {
        let y = n.composed(&input);
        if flat {
            y.flatten_from(1).unwrap()
        } else {
            y
        }
    };
    // the same r on both sides: a fixed function of the element index
    let r: Vec<f32> = (0..y.elem_count())
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let r = Tensor::from_vec(r, y.dims(), &Device::Cpu).unwrap();
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let mut out = vec![Some(y), g.get(x.as_tensor()).cloned()];
    out.extend(n.vars().into_iter().map(|v| g.get(v.as_tensor()).cloned()));
    out
}

#[allow(clippy::too_many_arguments)]
fn check_same(
    what: &str,
    batch: usize,
    c_in: usize,
    hw: (usize, usize),
    specs: &[Spec],
    input_grad: bool,
    u8_input: bool,
    flat: bool,
    tol: f32,
    compute: Compute,
) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(batch as u64 * 31 + c_in as u64);
    let n = net(c_in, specs, input_grad, DType::F32, 3, compute);
    let shape = (batch, c_in, hw.0, hw.1);
    let px: Vec<u8> = (0..batch * c_in * hw.0 * hw.1).map(|_| rng.gen()).collect();
    let xt = Tensor::from_slice(&px, shape, &Device::Cpu).unwrap();
    let x = Var::from_tensor(&xt.to_dtype(DType::F32).unwrap()).unwrap();
    let u8_x = u8_input.then_some(&xt);
    let a = outputs(&x, u8_x, &n, true, flat);
    let b = outputs(&x, u8_x, &n, false, flat);
    assert_eq!(a.len(), b.len());
    for (i, (p, q)) in a.iter().zip(&b).enumerate() {
        match (p, q) {
            (Some(p), Some(q)) => {
                let e = rel_err(p, q);
                assert!(e <= tol, "{what}: output/grad #{i}: rel err {e}");
            }
            (None, None) => {}
            _ => panic!("{what}: gradient #{i} present on one side only"),
        }
    }
    assert_eq!(
        a[1].is_some(),
        input_grad && !u8_input,
        "{what}: dx presence"
    );
    assert!(
        a[2..].iter().all(Option::is_some),
        "{what}: every parameter has a gradient"
    );
}

const PIXEL: [Spec; 3] = [(8, 3, 2, true), (8, 3, 1, true), (6, 3, 1, true)];
const STREAM: [Spec; 3] = [(7, 3, 1, true), (7, 3, 1, true), (5, 3, 1, false)];

#[test]
fn chain_matches_the_layers_one_by_one_in_fp32() {
    for batch in [1, 3, 8] {
        check_same(
            "pixel u8",
            batch,
            9,
            (23, 21),
            &PIXEL,
            false,
            true,
            true,
            1e-6,
            Compute::F32,
        );
        check_same(
            "pixel f32",
            batch,
            9,
            (23, 21),
            &PIXEL,
            false,
            false,
            false,
            1e-6,
            Compute::F32,
        );
        check_same(
            "stream",
            batch,
            6,
            (14, 17),
            &STREAM,
            true,
            false,
            false,
            1e-6,
            Compute::F32,
        );
        check_same(
            "stream flat",
            batch,
            6,
            (14, 17),
            &STREAM,
            true,
            false,
            true,
            1e-6,
            Compute::F32,
        );
    }
    // one layer, and a 1×1 layer (the sgemm path) inside the chain
    check_same(
        "one",
        2,
        3,
        (9, 9),
        &[(4, 3, 1, true)],
        true,
        false,
        false,
        1e-6,
        Compute::F32,
    );
    check_same(
        "with 1x1",
        5,
        4,
        (10, 12),
        &[(6, 3, 1, true), (5, 1, 1, false), (3, 3, 1, true)],
        true,
        false,
        false,
        1e-6,
        Compute::F32,
    );
}

#[test]
fn chain_matches_the_layers_one_by_one_in_bf16() {
    // both sides run the same kernels (bf16 AMX where the CPU has it, fp32
    // otherwise), so they agree to fp32 rounding
    check_same(
        "pixel bf16",
        4,
        9,
        (23, 21),
        &PIXEL,
        false,
        true,
        true,
        1e-5,
        Compute::BF16,
    );
    check_same(
        "stream bf16",
        3,
        32,
        (14, 17),
        &STREAM,
        true,
        false,
        false,
        1e-5,
        Compute::BF16,
    );
}

#[test]
fn chain_falls_back_off_the_fast_path_and_checks_its_input() {
    // f64 parameters: not the fast path; the composed layers run
    let n = net(3, &STREAM, true, DType::F64, 5, Compute::F32);
    let x = randn(231, 0f64, 1.0, (2, 3, 9, 10), &Device::Cpu);
    let a = conv_chain(&x, &n.layers(), false).unwrap();
    let b = n.composed(&x);
    let d = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!(d < 1e-12, "fallback differs by {d}");
    // f32 with candle's kernels asked for: the composed layers on candle's
    // conv2d, the same values as the fast chain
    let reference = net(3, &STREAM, true, DType::F32, 5, Compute::REFERENCE);
    let fast = net(3, &STREAM, true, DType::F32, 5, Compute::F32);
    let x = randn(234, 0f32, 1.0, (2, 3, 9, 10), &Device::Cpu);
    let a = conv_chain(&x, &reference.layers(), false).unwrap();
    let b = conv_chain(&x, &fast.layers(), false).unwrap();
    let e = rel_err(&a, &b);
    assert!(e <= 1e-5, "reference chain vs fast chain: rel err {e}");
    assert!(conv_chain(&x, &[], false).is_err(), "no layers is an error");
    let bad = Tensor::zeros((2, 4, 9, 10), DType::F64, &Device::Cpu).unwrap();
    assert!(
        conv_chain(&bad, &n.layers(), false).is_err(),
        "channel mismatch is an error"
    );
}

#[test]
fn chain_backward_matches_finite_differences() {
    // f32 (the op's arithmetic): coarse step, loose bound; no ReLU so the
    // loss is smooth (a kink crossed by the step would spoil the quotient)
    let specs = [(3, 3, 1, false), (2, 3, 1, false)];
    let n = net(2, &specs, true, DType::F32, 9, Compute::F32);
    let x = Var::from_tensor(&randn(232, 0f32, 1.0, (2, 2, 7, 8), &Device::Cpu)).unwrap();
    let r = randn(233, 0f32, 1.0, (2, 2, 3, 4), &Device::Cpu);
    let mut inputs = vec![x.clone()];
    inputs.extend(n.vars().into_iter().cloned());
    let rep = check_gradients(
        &inputs,
        || (conv_chain(x.as_tensor(), &n.layers(), false)? * &r)?.sum_all(),
        1e-2,
        12,
    )
    .unwrap();
    assert!(rep.max_abs_grad > 1e-2, "vacuous check: {rep:?}");
    assert!(rep.max_rel_err < 2e-3, "{rep:?}");
}
