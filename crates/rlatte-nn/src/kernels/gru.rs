//! [`gru_update`]: the gates of one GRU step (the "reset after" form of
//! [`crate::GruCell`]) as one fused CPU op with its backward.
//!
//! From the two affine maps `gx = x Wᵢᵀ + bᵢ` and `gh = h Wₕᵀ + bₕ`
//! (`[N, 3H]`, gates in the order z, r, n) and the state `h` (`[N, H]`):
//!
//! ```text
//! z = σ(gx_z + gh_z)   r = σ(gx_r + gh_r)   n = tanh(gx_n + r ⊙ gh_n)
//! h' = n + z ⊙ (h − n)
//! ```
//!
//! Composed from candle's ops this is about fifteen ops (three narrows of
//! each input, their sums, two sigmoids, a product, a tanh and the blend),
//! each a pass over `[N, H]` and an autograd node whose gradient candle
//! zero-fills and accumulates; Dreamer runs it on 2,500 rows in every
//! imagination step. Fused it is one pass forward and one backward, which
//! recomputes the gates from its inputs instead of keeping them:
//!
//! ```text
//! dpre_z = dh' ⊙ (h − n) ⊙ z(1 − z)      dpre_n = dh' ⊙ (1 − z) ⊙ (1 − n²)
//! dpre_r = dpre_n ⊙ gh_n ⊙ r(1 − r)      dh = dh' ⊙ z
//! dgx = [dpre_z, dpre_r, dpre_n]          dgh = [dpre_z, dpre_r, dpre_n ⊙ r]
//! ```
//!
//! Contiguous f32 CPU tensors with [`Kernels::Fast`] take the fused op;
//! anything else (f64 for gradient checks, other devices, the reference
//! kernels) the same formula in candle ops.

use candle_core::{CpuStorage, CustomOp3, DType, Error, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::Kernels;

/// Rows per rayon task; fewer rows run on the calling thread.
const ROWS_PER_TASK: usize = 64;

/// The GRU state after one step, `h' = n + z ⊙ (h − n)`, from `gx`, `gh`
/// (`[N, 3H]`) and `h` (`[N, H]`) as in the module docs; differentiable in
/// all three.
pub fn gru_update(gx: &Tensor, gh: &Tensor, h: &Tensor, kernels: Kernels) -> Result<Tensor> {
    let (rows, hidden) = h.dims2()?;
    if gx.dims() != [rows, 3 * hidden] || gh.dims() != [rows, 3 * hidden] {
        return Err(Error::Msg(format!(
            "gru_update: gates {:?} and {:?} do not fit the state {:?} (want [{rows}, {}])",
            gx.dims(),
            gh.dims(),
            h.dims(),
            3 * hidden
        )));
    }
    let fused = kernels.fast()
        && [gx, gh, h]
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if fused {
        gx.contiguous()?.apply_op3(
            &gh.contiguous()?,
            &h.contiguous()?,
            GruUpdate { rows, hidden },
        )
    } else {
        composed(gx, gh, h, hidden)
    }
}

/// The same formula in candle's ops.
fn composed(gx: &Tensor, gh: &Tensor, h: &Tensor, hd: usize) -> Result<Tensor> {
    let gate = |i: usize| -> Result<Tensor> {
        gx.narrow(D::Minus1, i * hd, hd)? + gh.narrow(D::Minus1, i * hd, hd)?
    };
    let z = candle_nn::ops::sigmoid(&gate(0)?)?;
    let r = candle_nn::ops::sigmoid(&gate(1)?)?;
    let n =
        (gx.narrow(D::Minus1, 2 * hd, hd)? + (r * gh.narrow(D::Minus1, 2 * hd, hd)?)?)?.tanh()?;
    &n + (z * (h - &n)?)?
}

#[inline(always)]
fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// The gates of one row at hidden unit `j`: `(z, r, n)`.
#[inline(always)]
fn gates(gx: &[f32], gh: &[f32], hd: usize, j: usize) -> (f32, f32, f32) {
    let z = sigmoid(gx[j] + gh[j]);
    let r = sigmoid(gx[hd + j] + gh[hd + j]);
    let n = (gx[2 * hd + j] + r * gh[2 * hd + j]).tanh();
    (z, r, n)
}

/// The custom op over `rows × hidden` states.
#[derive(Debug, Clone, Copy)]
struct GruUpdate {
    rows: usize,
    hidden: usize,
}

impl GruUpdate {
    fn forward(&self, gx: &[f32], gh: &[f32], h: &[f32]) -> Vec<f32> {
        let hd = self.hidden;
        let mut out = vec![0.0f32; self.rows * hd];
        type Row<'a> = (&'a mut [f32], ((&'a [f32], &'a [f32]), &'a [f32]));
        let row = |(o, ((gx, gh), h)): Row<'_>| {
            for j in 0..hd {
                let (z, _, n) = gates(gx, gh, hd, j);
                o[j] = n + z * (h[j] - n);
            }
        };
        let parallel = self.rows >= 2 * ROWS_PER_TASK;
        if parallel {
            out.par_chunks_mut(hd)
                .zip(
                    gx.par_chunks(3 * hd)
                        .zip(gh.par_chunks(3 * hd))
                        .zip(h.par_chunks(hd)),
                )
                .with_min_len(ROWS_PER_TASK)
                .for_each(row);
        } else {
            out.chunks_mut(hd)
                .zip(gx.chunks(3 * hd).zip(gh.chunks(3 * hd)).zip(h.chunks(hd)))
                .for_each(row);
        }
        out
    }

    /// `(dgx, dgh, dh)` for the output gradient `g` (every one computed;
    /// the caller drops those not needed).
    fn backward(
        &self,
        gx: &[f32],
        gh: &[f32],
        h: &[f32],
        g: &[f32],
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let hd = self.hidden;
        let mut dgx = vec![0.0f32; self.rows * 3 * hd];
        let mut dgh = vec![0.0f32; self.rows * 3 * hd];
        let mut dh = vec![0.0f32; self.rows * hd];
        type Row<'a> = (
            ((&'a mut [f32], &'a mut [f32]), &'a mut [f32]),
            (((&'a [f32], &'a [f32]), &'a [f32]), &'a [f32]),
        );
        let row = |(((dgx, dgh), dh), (((gx, gh), h), g)): Row<'_>| {
            for j in 0..hd {
                let (z, r, n) = gates(gx, gh, hd, j);
                let dz = g[j] * (h[j] - n) * z * (1.0 - z);
                let dn = g[j] * (1.0 - z) * (1.0 - n * n);
                let dr = dn * gh[2 * hd + j] * r * (1.0 - r);
                dh[j] = g[j] * z;
                dgx[j] = dz;
                dgh[j] = dz;
                dgx[hd + j] = dr;
                dgh[hd + j] = dr;
                dgx[2 * hd + j] = dn;
                dgh[2 * hd + j] = dn * r;
            }
        };
        if self.rows >= 2 * ROWS_PER_TASK {
            dgx.par_chunks_mut(3 * hd)
                .zip(dgh.par_chunks_mut(3 * hd))
                .zip(dh.par_chunks_mut(hd))
                .zip(
                    gx.par_chunks(3 * hd)
                        .zip(gh.par_chunks(3 * hd))
                        .zip(h.par_chunks(hd))
                        .zip(g.par_chunks(hd)),
                )
                .with_min_len(ROWS_PER_TASK)
                .for_each(row);
        } else {
            dgx.chunks_mut(3 * hd)
                .zip(dgh.chunks_mut(3 * hd))
                .zip(dh.chunks_mut(hd))
                .zip(
                    gx.chunks(3 * hd)
                        .zip(gh.chunks(3 * hd))
                        .zip(h.chunks(hd))
                        .zip(g.chunks(hd)),
                )
                .for_each(row);
        }
        (dgx, dgh, dh)
    }

    fn check(&self, gx: &[f32], gh: &[f32], h: &[f32]) -> Result<()> {
        let (n, hd) = (self.rows, self.hidden);
        if gx.len() != n * 3 * hd || gh.len() != n * 3 * hd || h.len() != n * hd {
            return Err(Error::Msg("gru_update: operand sizes do not match".into()));
        }
        Ok(())
    }
}

impl CustomOp3 for GruUpdate {
    fn name(&self) -> &'static str {
        "rlatte-gru-update"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let gx = super::conv_op::f32_slice(s1, l1, "GRU input gates")?;
        let gh = super::conv_op::f32_slice(s2, l2, "GRU hidden gates")?;
        let h = super::conv_op::f32_slice(s3, l3, "GRU state")?;
        self.check(gx, gh, h)?;
        Ok((
            CpuStorage::F32(self.forward(gx, gh, h)),
            Shape::from((self.rows, self.hidden)),
        ))
    }

    fn bwd(
        &self,
        gx: &Tensor,
        gh: &Tensor,
        h: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let need = (gx.track_op(), gh.track_op(), h.track_op());
        if need == (false, false, false) {
            return Ok((None, None, None));
        }
        let grad = grad.contiguous()?;
        use super::conv_op::with_cpu_f32;
        let (dgx, dgh, dh) = with_cpu_f32(gx, "GRU input gates", |gxs| {
            with_cpu_f32(gh, "GRU hidden gates", |ghs| {
                with_cpu_f32(h, "GRU state", |hs| {
                    with_cpu_f32(&grad, "GRU output gradient", |g| {
                        self.check(gxs, ghs, hs)?;
                        if g.len() != hs.len() {
                            return Err(Error::Msg(
                                "gru_update: gradient size does not match".into(),
                            ));
                        }
                        Ok(self.backward(gxs, ghs, hs, g))
                    })
                })
            })
        })?;
        let (n, hd, dev) = (self.rows, self.hidden, h.device());
        let keep = |want: bool, v: Vec<f32>, cols: usize| -> Result<Option<Tensor>> {
            want.then(|| Tensor::from_vec(v, (n, cols), dev))
                .transpose()
        };
        Ok((
            keep(need.0, dgx, 3 * hd)?,
            keep(need.1, dgh, 3 * hd)?,
            keep(need.2, dh, hd)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::randn;
    use candle_core::{Device, Var};

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        let s = b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        d.to_scalar::<f32>().unwrap() / s.max(1e-12)
    }

    #[test]
    fn fused_matches_the_composed_ops_forward_and_every_gradient() {
        let dev = Device::Cpu;
        // one row, a few, and enough rows for the parallel path (a short
        // last task); hidden sizes 1, odd, Dreamer's
        for (seed, rows, hd) in [
            (1u64, 1usize, 1usize),
            (2, 3, 5),
            (3, 257, 7),
            (4, 300, 200),
        ] {
            let gx = Var::from_tensor(&randn(seed, 0f32, 1.5, (rows, 3 * hd), &dev)).unwrap();
            let gh = Var::from_tensor(&randn(seed + 10, 0f32, 1.5, (rows, 3 * hd), &dev)).unwrap();
            let h = Var::from_tensor(&randn(seed + 20, 0f32, 1.0, (rows, hd), &dev)).unwrap();
            let dy = randn(seed + 30, 0f32, 1.0, (rows, hd), &dev);
            let fused = gru_update(&gx, &gh, &h, Kernels::Fast).unwrap();
            let reference = gru_update(&gx, &gh, &h, Kernels::Reference).unwrap();
            let what = format!("rows {rows} hidden {hd}");
            assert!(max_rel(&fused, &reference) < 1e-6, "{what}: forward");
            let loss = |y: &Tensor| (y * &dy).unwrap().sum_all().unwrap().backward().unwrap();
            let (gf, gr) = (loss(&fused), loss(&reference));
            for (name, v) in [("gx", &gx), ("gh", &gh), ("h", &h)] {
                let (a, b) = (gf.get(v).unwrap(), gr.get(v).unwrap());
                assert!(max_rel(a, b) < 1e-5, "{what}: d{name} {}", max_rel(a, b));
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        // two chained steps, as the recurrence differentiates them; f32,
        // so the step is large and the tolerance loose: a wrong factor in
        // any gate's derivative is an O(1) error
        let dev = Device::Cpu;
        let (rows, hd) = (3, 4);
        let vars = [
            Var::from_tensor(&randn(5, 0f32, 1.0, (rows, 3 * hd), &dev)).unwrap(),
            Var::from_tensor(&randn(6, 0f32, 1.0, (rows, 3 * hd), &dev)).unwrap(),
            Var::from_tensor(&randn(7, 0f32, 1.0, (rows, hd), &dev)).unwrap(),
        ];
        let target = randn(8, 0f32, 1.0, (rows, hd), &dev);
        let report = crate::gradcheck::check_gradients(
            &vars,
            || {
                let h1 = gru_update(&vars[0], &vars[1], &vars[2], Kernels::Fast)?;
                let h2 = gru_update(&vars[0], &vars[1], &h1, Kernels::Fast)?;
                (h2 - &target)?.sqr()?.sum_all()
            },
            1e-2,
            60,
        )
        .unwrap();
        assert!(report.max_abs_grad > 0.05, "vacuous: {report:?}");
        assert!(report.max_rel_err < 2e-2, "{report:?}");
    }

    #[test]
    fn untracked_inputs_get_no_gradient_and_bad_shapes_are_errors() {
        let dev = Device::Cpu;
        let gx = Var::from_tensor(&randn(1, 0f32, 1.0, (2, 6), &dev)).unwrap();
        let gh = randn(2, 0f32, 1.0, (2, 6), &dev);
        let h = randn(3, 0f32, 1.0, (2, 2), &dev);
        let y = gru_update(&gx, &gh, &h, Kernels::Fast).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&gx).is_some());
        assert!(g.get(&gh).is_none() && g.get(&h).is_none());
        let e = gru_update(&gx, &gh, &randn(4, 0f32, 1.0, (2, 3), &dev), Kernels::Fast)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not fit"), "{e}");
    }
}
