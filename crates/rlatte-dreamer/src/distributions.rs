//! The distributions of Dreamer, as tensor functions: the KL divergence of
//! two diagonal Gaussians with the free-nats floor, the log-likelihood of a
//! unit-variance Gaussian (image, reward and value heads), and the actor's
//! tanh-transformed Gaussian (its mean and std from the network output,
//! reparameterised samples, and log-probabilities).

use candle_core::{Tensor, D};

/// `½ log 2π`.
pub const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// `KL(q ‖ p)` of diagonal Gaussians, summed over the last dimension:
/// `Σ log(σₚ/σ_q) + (σ_q² + (μ_q − μₚ)²) / (2σₚ²) − ½`. Shapes `[.., D]` → `[..]`.
pub fn diag_normal_kl(
    q_mean: &Tensor,
    q_std: &Tensor,
    p_mean: &Tensor,
    p_std: &Tensor,
) -> candle_core::Result<Tensor> {
    let log_ratio = (p_std.log()? - q_std.log()?)?;
    let num = (q_std.sqr()? + (q_mean - p_mean)?.sqr()?)?;
    let quad = (num / (p_std.sqr()? * 2.0)?)?;
    ((log_ratio + quad)? - 0.5)?.sum(D::Minus1)
}

/// `max(kl, free_nats)`: the KL term Dreamer optimises. Below the floor the
/// value is the floor and the gradient is zero, so the posterior is free to
/// carry that much information.
pub fn free_nats(kl: &Tensor, free_nats: f64) -> candle_core::Result<Tensor> {
    // relu(kl − f) + f: exact gradient 0 below the floor, 1 above it.
    (kl - free_nats)?.relu()? + free_nats
}

/// Log-density of `x` under a Gaussian of mean `mean` and unit variance,
/// summed over the last `event_dims` dimensions:
/// `Σ −½ (x − μ)² − ½ log 2π`.
pub fn unit_normal_log_prob(
    x: &Tensor,
    mean: &Tensor,
    event_dims: usize,
) -> candle_core::Result<Tensor> {
    let mut lp = (((x - mean)?.sqr()? * -0.5)? - HALF_LOG_2PI)?;
    for _ in 0..event_dims {
        lp = lp.sum(D::Minus1)?;
    }
    Ok(lp)
}

/// The mean over all leading dimensions of [`unit_normal_log_prob`]:
/// `−½ Σ (x − μ)² / n − ½ log 2π · e`, with `e` elements per event and `n`
/// events. The same value as `unit_normal_log_prob(..).mean_all()`, in one
/// sum over the elements (the image term runs over 2,500 frames of 12,288
/// values, where every extra pass costs).
pub fn mean_unit_normal_log_prob(
    x: &Tensor,
    mean: &Tensor,
    event_dims: usize,
) -> candle_core::Result<Tensor> {
    let dims = x.dims();
    let split = dims.len().saturating_sub(event_dims);
    let event: usize = dims[split..].iter().product();
    let events = dims[..split].iter().product::<usize>().max(1);
    let sq = (x - mean)?.sqr()?.sum_all()?;
    (sq * (-0.5 / events as f64))? - HALF_LOG_2PI * event as f64
}

/// The actor's Gaussian before the tanh: from the network output `[.., 2A]`
/// (mean in the first `A` columns, std in the last `A`),
/// `μ = scale · tanh(m / scale)` and `σ = softplus(s + softplus⁻¹(init_std)) + min_std`.
pub fn actor_normal(
    out: &Tensor,
    mean_scale: f64,
    init_std: f64,
    min_std: f64,
) -> candle_core::Result<(Tensor, Tensor)> {
    let a = out.dim(D::Minus1)? / 2;
    let m = out.narrow(D::Minus1, 0, a)?;
    let s = out.narrow(D::Minus1, a, a)?;
    let mean = ((m / mean_scale)?.tanh()? * mean_scale)?;
    let raw_init = inverse_softplus(init_std);
    let std = (softplus(&(s + raw_init)?)? + min_std)?;
    Ok((mean, std))
}

/// `softplus(x) = log(1 + eˣ)`, computed stably as `relu(x) + log(1 + e^{−|x|})`.
pub fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + ((x.abs()?.neg()?.exp()? + 1.0)?.log()?)
}

/// `softplus⁻¹(y) = log(eʸ − 1)`.
pub fn inverse_softplus(y: f64) -> f64 {
    y.exp_m1().ln()
}

/// `log(1 − tanh(u)²) = 2 (log 2 − u − softplus(−2u))`, stable for large |u|.
pub fn log1m_tanh_sq(u: f64) -> f64 {
    let sp = if -2.0 * u > 30.0 {
        -2.0 * u
    } else {
        (-2.0 * u).exp().ln_1p()
    };
    2.0 * (std::f64::consts::LN_2 - u - sp)
}

/// Log-probability of `a = tanh(u)` under the tanh-transformed diagonal
/// Gaussian `tanh(N(μ, σ))`, given the pre-tanh value `u`:
/// `Σ [log N(u; μ, σ) − log(1 − tanh(u)²)]`.
pub fn tanh_normal_log_prob(u: &[f64], mean: &[f64], std: &[f64]) -> f64 {
    u.iter()
        .zip(mean.iter().zip(std))
        .map(|(&u, (&m, &s))| {
            let z = (u - m) / s;
            -0.5 * z * z - s.ln() - HALF_LOG_2PI - log1m_tanh_sq(u)
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn t(v: &[f64]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn kl_matches_the_closed_form_and_free_nats_floor_it() {
        let (qm, qs, pm, ps) = ([0.3, -1.0], [0.5, 2.0], [0.0, 0.5], [1.0, 0.7]);
        let got = diag_normal_kl(&t(&qm), &t(&qs), &t(&pm), &t(&ps))
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let want: f64 = (0..2)
            .map(|i| {
                (ps[i] / qs[i]).ln()
                    + (qs[i] * qs[i] + (qm[i] - pm[i]).powi(2)) / (2.0 * ps[i] * ps[i])
                    - 0.5
            })
            .sum();
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // KL of a distribution with itself is zero.
        let z = diag_normal_kl(&t(&qm), &t(&qs), &t(&qm), &t(&qs)).unwrap();
        assert!(z.to_scalar::<f64>().unwrap().abs() < 1e-15);
        // The floor: value and gradient below and above it.
        for (kl, want_val, want_grad) in [(1.2, 3.0, 0.0), (4.5, 4.5, 1.0)] {
            let v = Var::new(kl, &Device::Cpu).unwrap();
            let y = free_nats(v.as_tensor(), 3.0).unwrap();
            assert!((y.to_scalar::<f64>().unwrap() - want_val).abs() < 1e-12);
            let g = y.backward().unwrap();
            let g = g.get(v.as_tensor()).map(|g| g.to_scalar::<f64>().unwrap());
            assert_eq!(g.unwrap_or(0.0), want_grad, "kl {kl}");
        }
    }

    #[test]
    fn unit_normal_log_prob_sums_the_event_dimensions() {
        let x = Tensor::new(&[[[1.0f64, 2.0], [0.0, -1.0]]], &Device::Cpu).unwrap();
        let m = Tensor::new(&[[[0.5f64, 2.0], [1.0, 1.0]]], &Device::Cpu).unwrap();
        let lp = unit_normal_log_prob(&x, &m, 2).unwrap();
        assert_eq!(lp.dims(), &[1]);
        let want = -0.5 * (0.25 + 0.0 + 1.0 + 4.0) - 4.0 * HALF_LOG_2PI;
        assert!((lp.to_vec1::<f64>().unwrap()[0] - want).abs() < 1e-12);
    }

    #[test]
    fn the_mean_log_prob_equals_the_mean_of_the_summed_log_probs() {
        let dev = Device::Cpu;
        let v = |f: f64| (0..120).map(|i| (i as f64 * f).sin()).collect::<Vec<_>>();
        let x = Tensor::from_vec(v(0.37), (4, 3, 5, 2), &dev).unwrap();
        let m = Tensor::from_vec(v(1.91), (4, 3, 5, 2), &dev).unwrap();
        for event_dims in [0, 1, 3] {
            let want = unit_normal_log_prob(&x, &m, event_dims)
                .unwrap()
                .mean_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            let got = mean_unit_normal_log_prob(&x, &m, event_dims)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            assert!((got - want).abs() < 1e-12, "{event_dims}: {got} vs {want}");
        }
    }

    #[test]
    fn actor_normal_and_tanh_log_prob_against_hand_computations() {
        let out = Tensor::new(&[[12.0f64, -0.3, 0.0, -20.0]], &Device::Cpu).unwrap();
        let (mean, std) = actor_normal(&out, 5.0, 5.0, 1e-4).unwrap();
        let (mean, std) = (
            mean.to_vec2::<f64>().unwrap(),
            std.to_vec2::<f64>().unwrap(),
        );
        let sp = |x: f64| (1.0 + x.exp()).ln();
        let raw = (5.0f64.exp() - 1.0).ln();
        assert!((mean[0][0] - 5.0 * (12.0f64 / 5.0).tanh()).abs() < 1e-12);
        assert!((mean[0][1] - 5.0 * (-0.3f64 / 5.0).tanh()).abs() < 1e-12);
        // A zero output gives the initial std; a very negative one the minimum.
        assert!((std[0][0] - (5.0 + 1e-4)).abs() < 1e-10, "{}", std[0][0]);
        assert!((std[0][1] - (sp(-20.0 + raw) + 1e-4)).abs() < 1e-12);
        // Log-probability of tanh(u): density of u over |d tanh/du| = 1 − tanh².
        let (u, m, s) = ([0.4, -2.5], [0.1, -1.0], [0.8, 0.3]);
        let got = tanh_normal_log_prob(&u, &m, &s);
        let want: f64 = (0..2)
            .map(|i| {
                let z: f64 = (u[i] - m[i]) / s[i];
                let dens = (-0.5 * z * z).exp() / (s[i] * (2.0 * std::f64::consts::PI).sqrt());
                let jac = 1.0 - u[i].tanh().powi(2);
                (dens / jac).ln()
            })
            .sum();
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // Stable far in the tails where 1 − tanh² underflows.
        assert!(log1m_tanh_sq(40.0).is_finite() && log1m_tanh_sq(-40.0).is_finite());
        assert!((log1m_tanh_sq(40.0) - 2.0 * (std::f64::consts::LN_2 - 40.0)).abs() < 1e-9);
        let soft = softplus(&t(&[-50.0, 0.0, 50.0]))
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        assert!((soft[1] - 2f64.ln()).abs() < 1e-15 && (soft[2] - 50.0).abs() < 1e-12);
        assert!((0.0..1e-20).contains(&soft[0]), "{}", soft[0]);
        assert!((inverse_softplus(sp(0.7)) - 0.7).abs() < 1e-12);
    }
}
