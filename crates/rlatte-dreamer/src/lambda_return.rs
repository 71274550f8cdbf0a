//! λ-returns over an imagined trajectory (Dreamer's value targets and the
//! actor's objective): with `R_H = v_H` (the bootstrap),
//! `R_t = r_t + γ_t ((1 − λ) v_{t+1} + λ R_{t+1})`, computed backwards in time.

use candle_core::Tensor;

/// λ-returns for `t = 0..T`, from the per-step `rewards[t]`, `values[t]` and
/// discounts `pcont[t]` (each a list of `T` tensors of one shape, time along
/// the list) and the bootstrap value `bootstrap` (the value after the last
/// step). `values[t]` is the value of the state `t` whose reward is
/// `rewards[t]`; the target of step `t` uses `values[t + 1]` (or the
/// bootstrap at the end). Gradients flow through every input.
pub fn lambda_returns(
    rewards: &[Tensor],
    values: &[Tensor],
    pcont: &[Tensor],
    bootstrap: &Tensor,
    lambda: f64,
) -> candle_core::Result<Vec<Tensor>> {
    let n = rewards.len();
    if values.len() != n || pcont.len() != n {
        candle_core::bail!(
            "lambda_returns: {n} rewards, {} values, {} discounts",
            values.len(),
            pcont.len()
        );
    }
    let mut out: Vec<Tensor> = Vec::with_capacity(n);
    let mut next_return = bootstrap.clone();
    for t in (0..n).rev() {
        let next_value = if t + 1 < n { &values[t + 1] } else { bootstrap };
        let mix = ((next_value * (1.0 - lambda))? + (&next_return * lambda)?)?;
        let r = (&rewards[t] + (&pcont[t] * mix)?)?;
        out.push(r.clone());
        next_return = r;
    }
    out.reverse();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The λ-return by its definition as a weighted sum of n-step returns
    /// (one trajectory, constant discount): `R^λ_t = (1 − λ) Σ_{n=1}^{H−t−1}
    /// λ^{n−1} G^n_t + λ^{H−t−1} G^{H−t}_t`, `G^n_t = Σ_{k<n} γ^k r_{t+k} + γ^n v_{t+n}`.
    fn by_definition(r: &[f64], v: &[f64], boot: f64, g: f64, l: f64) -> Vec<f64> {
        let h = r.len();
        let value = |i: usize| if i < h { v[i] } else { boot };
        let g_n = |t: usize, n: usize| {
            (0..n).map(|k| g.powi(k as i32) * r[t + k]).sum::<f64>()
                + g.powi(n as i32) * value(t + n)
        };
        (0..h)
            .map(|t| {
                let m = h - t;
                (1..m)
                    .map(|n| (1.0 - l) * l.powi(n as i32 - 1) * g_n(t, n))
                    .sum::<f64>()
                    + l.powi(m as i32 - 1) * g_n(t, m)
            })
            .collect()
    }

    #[test]
    fn equals_the_weighted_sum_of_n_step_returns() {
        let dev = Device::Cpu;
        let r = [0.5, -1.0, 2.0, 0.25, 1.5];
        let v = [3.0, 1.0, -0.5, 2.0, 0.7];
        let (boot, g, l) = (1.3, 0.99, 0.95);
        let s = |x: f64| Tensor::new(&[x], &dev).unwrap();
        let rets = lambda_returns(&r.map(s), &v.map(s), &[g; 5].map(s), &s(boot), l).unwrap();
        let want = by_definition(&r, &v, boot, g, l);
        for (got, want) in rets.iter().zip(&want) {
            let got = got.to_vec1::<f64>().unwrap()[0];
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        // λ = 0: one-step TD targets; λ = 1: discounted reward sum plus bootstrap.
        let td = lambda_returns(&r.map(s), &v.map(s), &[g; 5].map(s), &s(boot), 0.0).unwrap();
        assert!((td[1].to_vec1::<f64>().unwrap()[0] - (r[1] + g * v[2])).abs() < 1e-12);
        let mc = lambda_returns(&r.map(s), &v.map(s), &[g; 5].map(s), &s(boot), 1.0).unwrap();
        let want0 = (0..5).map(|k| g.powi(k) * r[k as usize]).sum::<f64>() + g.powi(5) * boot;
        assert!((mc[0].to_vec1::<f64>().unwrap()[0] - want0).abs() < 1e-12);
        assert!(lambda_returns(&r.map(s), &v.map(s)[..4], &[g; 5].map(s), &s(boot), l).is_err());
    }
}
