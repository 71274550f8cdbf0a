//! The tanh-squashed diagonal Gaussian policy of SAC as RAD runs it: log σ
//! rescaled into [−10, 2], reparameterised samples `a = tanh(μ + σ ε)`, their
//! log-probability, and the deterministic action `tanh(μ)`.

use candle_core::{Device, Tensor, D};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::{NnError, Result};

/// Lower bound of log σ.
pub const LOG_STD_MIN: f64 = -10.0;
/// Upper bound of log σ.
pub const LOG_STD_MAX: f64 = 2.0;
/// Added inside `log(1 − a² + ·)` of the tanh correction.
pub const TANH_EPS: f64 = 1e-6;

/// `log σ = LOG_STD_MIN + ½ (LOG_STD_MAX − LOG_STD_MIN) (tanh(raw) + 1)`.
pub fn rescale_log_std(raw: &Tensor) -> candle_core::Result<Tensor> {
    (raw.tanh()? + 1.0)?.affine(0.5 * (LOG_STD_MAX - LOG_STD_MIN), LOG_STD_MIN)
}

/// A batch of tanh-squashed Gaussians with mean `μ` and log std `log σ`, both `[B, A]`.
#[derive(Debug, Clone)]
pub struct SquashedGaussian {
    mu: Tensor,
    log_std: Tensor,
}

/// One reparameterised sample of a [`SquashedGaussian`].
#[derive(Debug, Clone)]
pub struct PolicySample {
    /// `a = tanh(u)`, `[B, A]`, in (−1, 1).
    pub action: Tensor,
    /// `u = μ + σ ε`, `[B, A]`.
    pub pre_tanh: Tensor,
    /// `log π(a|s)`, `[B, 1]`.
    pub log_prob: Tensor,
}

impl SquashedGaussian {
    /// From `μ` and an already bounded `log σ` (same shape `[B, A]`).
    pub fn new(mu: Tensor, log_std: Tensor) -> Result<Self> {
        if mu.dims() != log_std.dims() || mu.rank() != 2 {
            return Err(NnError::Shape {
                what: "log_std".into(),
                expected: format!("[B, A] equal to mu {:?}", mu.dims()),
                got: log_std.dims().to_vec(),
            });
        }
        Ok(Self { mu, log_std })
    }

    /// From `μ` and the raw network output for log σ, rescaled with [`rescale_log_std`].
    pub fn from_raw(mu: Tensor, log_std_raw: &Tensor) -> Result<Self> {
        Self::new(mu, rescale_log_std(log_std_raw)?)
    }

    /// From an actor output `[B, 2A]` holding `μ` in the first `A` columns and
    /// raw log σ in the last `A` (RAD's `chunk(2, dim=-1)`).
    pub fn from_actor_output(out: &Tensor) -> Result<Self> {
        let (_, two_a) = out.dims2()?;
        if two_a % 2 != 0 {
            return Err(NnError::Shape {
                what: "actor output".into(),
                expected: "[B, 2A]".into(),
                got: out.dims().to_vec(),
            });
        }
        let a = two_a / 2;
        Self::from_raw(out.narrow(1, 0, a)?, &out.narrow(1, a, a)?)
    }

    /// The mean `μ`, `[B, A]`.
    pub fn mu(&self) -> &Tensor {
        &self.mu
    }

    /// The bounded `log σ`, `[B, A]`.
    pub fn log_std(&self) -> &Tensor {
        &self.log_std
    }

    /// The deterministic (evaluation) action `tanh(μ)`.
    pub fn mode(&self) -> Result<Tensor> {
        Ok(self.mu.tanh()?)
    }

    /// Sample with the given standard-normal noise `ε` (`[B, A]`, treated as a
    /// constant). Differentiable with respect to `μ` and `log σ`:
    /// `log π = Σᵢ [−½ εᵢ² − log σᵢ − ½ log 2π] − Σᵢ log(1 − aᵢ² + 1e−6)`.
    pub fn sample_with_noise(&self, eps: &Tensor) -> Result<PolicySample> {
        if eps.dims() != self.mu.dims() {
            return Err(NnError::Shape {
                what: "noise".into(),
                expected: format!("{:?}", self.mu.dims()),
                got: eps.dims().to_vec(),
            });
        }
        let eps = eps.detach().to_dtype(self.mu.dtype())?;
        let std = self.log_std.exp()?;
        let pre_tanh = (&self.mu + std.mul(&eps)?)?;
        let action = pre_tanh.tanh()?;
        let a_dim = self.mu.dim(1)? as f64;
        let gauss = ((eps.sqr()? * -0.5)? - &self.log_std)?
            .sum_keepdim(D::Minus1)?
            .affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln() * a_dim)?;
        // (1 − a²) + 1e−6, in torch's order of operations.
        let correction = (action.sqr()?.affine(-1.0, 1.0)? + TANH_EPS)?
            .log()?
            .sum_keepdim(D::Minus1)?;
        let log_prob = (gauss - correction)?;
        Ok(PolicySample {
            action,
            pre_tanh,
            log_prob,
        })
    }

    /// Sample with noise drawn from `rng` (on the CPU, then moved to `μ`'s device).
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<PolicySample> {
        let eps = standard_normal(self.mu.dims(), self.mu.device(), rng)?;
        self.sample_with_noise(&eps)
    }
}

/// An f32 tensor of the given shape with i.i.d. N(0, 1) entries drawn from `rng`.
pub fn standard_normal<R: Rng + ?Sized>(
    shape: &[usize],
    device: &Device,
    rng: &mut R,
) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use candle_core::{DType, Var};
    use rand::SeedableRng;

    #[test]
    fn log_prob_matches_the_formula_by_hand() {
        let dev = Device::Cpu;
        let mu = [0.3f64, -0.7, 1.1];
        let raw = [0.2f64, -1.5, 0.9];
        let eps = [0.5f64, -1.2, 0.1];
        let d = SquashedGaussian::from_raw(
            Tensor::new(&[mu], &dev).unwrap(),
            &Tensor::new(&[raw], &dev).unwrap(),
        )
        .unwrap();
        let s = d
            .sample_with_noise(&Tensor::new(&[eps], &dev).unwrap())
            .unwrap();
        let mut lp = 0.0;
        let mut acts = vec![];
        for i in 0..3 {
            let ls = -10.0 + 6.0 * (raw[i].tanh() + 1.0);
            let a = (mu[i] + ls.exp() * eps[i]).tanh();
            acts.push(a);
            lp += -0.5 * eps[i] * eps[i] - ls - 0.5 * (2.0 * std::f64::consts::PI).ln();
            lp -= (1.0 - a * a + 1e-6).ln();
        }
        let got = s.log_prob.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(s.log_prob.dims(), &[1, 1]);
        assert!((got[0] - lp).abs() < 1e-10, "{} vs {lp}", got[0]);
        let a = s.action.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for i in 0..3 {
            assert!((a[i] - acts[i]).abs() < 1e-12);
        }
        let m = d
            .mode()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        assert!((m[2] - 1.1f64.tanh()).abs() < 1e-12);
    }

    #[test]
    fn log_std_is_bounded() {
        let dev = Device::Cpu;
        let raw = Tensor::new(&[[-100f32, 0.0, 100.0]], &dev).unwrap();
        let ls = rescale_log_std(&raw)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            (ls[0] - -10.0).abs() < 1e-5
                && (ls[1] - -4.0).abs() < 1e-5
                && (ls[2] - 2.0).abs() < 1e-5
        );
    }

    #[test]
    fn gradient_check_of_log_prob_and_action_f64() {
        let dev = Device::Cpu;
        // seeded inputs: candle's own `randn` is unseeded, and some draws put
        // an action so close to ±1 that central differences lose accuracy
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let mut normal = |std: f64| {
            let v: Vec<f64> = (0..6)
                .map(|_| std * Distribution::<f64>::sample(&StandardNormal, &mut rng))
                .collect();
            Tensor::from_vec(v, (3, 2), &dev).unwrap()
        };
        let mu = Var::from_tensor(&normal(0.5)).unwrap();
        let raw = Var::from_tensor(&normal(0.5)).unwrap();
        let eps = normal(1.0);
        let r = normal(1.0);
        let f = || {
            let d = SquashedGaussian::from_raw(mu.as_tensor().clone(), raw.as_tensor())
                .map_err(candle_core::Error::wrap)?;
            let s = d
                .sample_with_noise(&eps)
                .map_err(candle_core::Error::wrap)?;
            s.log_prob.sum_all()? + s.action.mul(&r)?.sum_all()?
        };
        let rep = check_gradients(&[mu.clone(), raw.clone()], f, 1e-6, 100).unwrap();
        assert_eq!(rep.checked, 12);
        assert!(rep.max_abs_grad > 0.1);
        assert!(rep.max_rel_err < 1e-6, "{rep:?}");
    }

    #[test]
    fn seeded_sampling_is_reproducible_and_shapes_are_checked() {
        let dev = Device::Cpu;
        let out = Tensor::zeros((4, 6), DType::F32, &dev).unwrap();
        let d = SquashedGaussian::from_actor_output(&out).unwrap();
        assert_eq!(d.mu().dims(), &[4, 3]);
        let s1 = d
            .sample(&mut rand_chacha::ChaCha8Rng::seed_from_u64(3))
            .unwrap();
        let s2 = d
            .sample(&mut rand_chacha::ChaCha8Rng::seed_from_u64(3))
            .unwrap();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&s1.action), v(&s2.action));
        assert!(v(&s1.action).iter().all(|a| a.abs() < 1.0));
        assert!(SquashedGaussian::from_actor_output(
            &Tensor::zeros((4, 5), DType::F32, &dev).unwrap()
        )
        .is_err());
        assert!(d
            .sample_with_noise(&Tensor::zeros((4, 2), DType::F32, &dev).unwrap())
            .is_err());
    }
}
