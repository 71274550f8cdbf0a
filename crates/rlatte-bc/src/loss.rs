//! The behaviour-cloning loss −E[log π(a|s)] and the action MSE metric.
//!
//! The actor is RAD's tanh-squashed Gaussian: u ~ N(μ, σ²), a = tanh(u). The
//! log-density of the squashed Gaussian at a dataset action a is obtained by
//! inverting the squashing:
//!
//! 1. clip a to ±(1 − 10⁻⁶) ([`ACTION_CLIP`]) so that u stays finite for
//!    saturated expert actions (|a| = 1 gives |u| ≈ 7.25 after clipping);
//! 2. u = atanh(a) = ½ (ln(1 + a) − ln(1 − a));
//! 3. log π(a|s) = Σᵢ [−½ ((uᵢ − μᵢ)/σᵢ)² − log σᵢ − ½ log 2π] − Σᵢ log(1 − aᵢ² + 10⁻⁶),
//!
//! the Gaussian log-density of u minus the log of the tanh Jacobian
//! |da/du| = 1 − a², with the same 10⁻⁶ ([`JACOBIAN_EPS`]) that RAD's actor
//! uses in its own log π. The Jacobian term does not depend on the network
//! (a comes from the dataset), so it shifts the NLL but not its gradient.

use candle_core::{DType, Tensor, D};

use crate::error::Result;

/// Dataset actions are clipped to ±`ACTION_CLIP` before atanh.
pub const ACTION_CLIP: f64 = 1.0 - 1e-6;
/// Added inside the log of the tanh Jacobian, as in RAD's actor.
pub const JACOBIAN_EPS: f64 = 1e-6;

/// Per-sample log π(a|s), shape `[B]`, of actions `action` `[B, A]` under the
/// squashed Gaussian with pre-tanh mean `mu` and log standard deviation `log_std` (both `[B, A]`).
pub fn squashed_gaussian_log_prob(
    mu: &Tensor,
    log_std: &Tensor,
    action: &Tensor,
) -> Result<Tensor> {
    // The action side is data, not parameters: invert the squashing in f64
    // (f32 cannot hold 1 − 10⁻⁶ accurately), then come back to the network's dtype.
    let a = action
        .to_dtype(DType::F64)?
        .clamp(-ACTION_CLIP, ACTION_CLIP)?;
    let u = (((&a + 1.0)?.log()? - (a.affine(-1.0, 1.0)?).log()?)? * 0.5)?;
    let log_jacobian = a
        .sqr()?
        .affine(-1.0, 1.0 + JACOBIAN_EPS)?
        .log()?
        .sum(D::Minus1)?
        .to_dtype(mu.dtype())?;
    let u = u.to_dtype(mu.dtype())?.detach();
    let z = ((u - mu)? * log_std.neg()?.exp()?)?;
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let gaussian = ((z.sqr()? * -0.5)? - log_std)?.affine(1.0, -half_log_2pi)?;
    Ok((gaussian.sum(D::Minus1)? - log_jacobian.detach())?)
}

/// The behaviour-cloning loss: mean over the batch of −log π(a|s), a scalar tensor.
pub fn bc_nll(mu: &Tensor, log_std: &Tensor, action: &Tensor) -> Result<Tensor> {
    Ok(squashed_gaussian_log_prob(mu, log_std, action)?
        .mean_all()?
        .neg()?)
}

/// Per-sample squared error summed over action dimensions, `[B]`, of the
/// deterministic action tanh(μ) against the dataset action (not clipped).
pub fn action_squared_error(mu: &Tensor, action: &Tensor) -> Result<Tensor> {
    Ok((mu.tanh()? - action)?.sqr()?.sum(D::Minus1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn t(v: &[f32], shape: (usize, usize)) -> Tensor {
        Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
    }

    /// log π in f64, straight from the formula.
    fn reference(mu: f64, log_std: f64, a: f64) -> f64 {
        let a = a.clamp(-ACTION_CLIP, ACTION_CLIP);
        let u = a.atanh();
        let z = (u - mu) / log_std.exp();
        -0.5 * z * z
            - log_std
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - a * a + JACOBIAN_EPS).ln()
    }

    #[test]
    fn matches_the_formula_including_saturated_actions() {
        let mu = [0.3f32, -1.0, 2.0, 0.0];
        let ls = [-0.5f32, 0.2, -2.0, 1.0];
        let a = [0.1f32, -0.9, 1.0, -1.0];
        let lp = squashed_gaussian_log_prob(&t(&mu, (4, 1)), &t(&ls, (4, 1)), &t(&a, (4, 1)))
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for i in 0..4 {
            let r = reference(mu[i] as f64, ls[i] as f64, a[i] as f64);
            assert!(lp[i].is_finite());
            assert!(
                (lp[i] as f64 - r).abs() < 2e-3 * r.abs().max(1.0),
                "{i}: {} vs {r}",
                lp[i]
            );
        }
        // Two dimensions sum.
        let two = squashed_gaussian_log_prob(
            &t(&mu[..2], (1, 2)),
            &t(&ls[..2], (1, 2)),
            &t(&a[..2], (1, 2)),
        )
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
        assert!((two - (lp[0] + lp[1])).abs() < 1e-4);
    }

    #[test]
    fn is_a_density_on_the_open_interval() {
        // ∫ π(a) da over (-1, 1) = 1 (midpoint rule on a fine grid).
        let n = 200_000;
        let (mu, ls) = (0.4, -0.7);
        let h = 2.0 / n as f64;
        let integral: f64 = (0..n)
            .map(|i| reference(mu, ls, -1.0 + (i as f64 + 0.5) * h).exp() * h)
            .sum();
        assert!((integral - 1.0).abs() < 1e-3, "{integral}");
        // and the tensor version agrees with the reference at a few points
        let pts: Vec<f32> = (0..9).map(|i| -0.8 + 0.2 * i as f32).collect();
        let lp = squashed_gaussian_log_prob(
            &t(&[mu as f32; 9], (9, 1)),
            &t(&[ls as f32; 9], (9, 1)),
            &t(&pts, (9, 1)),
        )
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
        for (p, l) in pts.iter().zip(lp) {
            assert!((l as f64 - reference(mu, ls, *p as f64)).abs() < 1e-4);
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let mu0 = [0.3f32, -0.4, 1.2, 0.0, 0.7, -1.5];
        let ls0 = [-0.5f32, 0.2, -1.0, 0.4, -0.2, 0.1];
        let act = t(&[0.2, -0.7, 0.95, -0.1, 1.0, -0.3], (3, 2));
        let mu = Var::from_tensor(&t(&mu0, (3, 2))).unwrap();
        let ls = Var::from_tensor(&t(&ls0, (3, 2))).unwrap();
        let loss = bc_nll(mu.as_tensor(), ls.as_tensor(), &act).unwrap();
        let grads = loss.backward().unwrap();
        let g_mu = grads
            .get(mu.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let g_ls = grads
            .get(ls.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let f = |m: &[f32], l: &[f32]| -> f64 {
            let m = Tensor::from_slice(m, (3, 2), &dev)
                .unwrap()
                .to_dtype(candle_core::DType::F64)
                .unwrap();
            let l = Tensor::from_slice(l, (3, 2), &dev)
                .unwrap()
                .to_dtype(candle_core::DType::F64)
                .unwrap();
            let a = act.to_dtype(candle_core::DType::F64).unwrap();
            bc_nll(&m, &l, &a).unwrap().to_scalar::<f64>().unwrap()
        };
        let h = 1e-3f32;
        for i in 0..6 {
            for (which, g) in [(0, &g_mu), (1, &g_ls)] {
                let (mut mp, mut mm) = (mu0, mu0);
                let (mut lp, mut lm) = (ls0, ls0);
                if which == 0 {
                    mp[i] += h;
                    mm[i] -= h;
                } else {
                    lp[i] += h;
                    lm[i] -= h;
                }
                let fd = (f(&mp, &lp) - f(&mm, &lm)) / (2.0 * h as f64);
                let tol = 2e-3 * fd.abs().max(1.0);
                assert!(
                    (g[i] as f64 - fd).abs() < tol,
                    "param {which} idx {i}: {} vs {fd}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn mse_uses_tanh_of_the_mean() {
        let mu = t(&[0.0, 100.0], (1, 2));
        let a = t(&[0.5, 1.0], (1, 2));
        let se = action_squared_error(&mu, &a)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        assert!((se - 0.25).abs() < 1e-6);
    }
}
