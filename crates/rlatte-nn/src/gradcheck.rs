//! Finite-difference gradient checking: compares the gradients candle's
//! backward computes with central differences of the same scalar function.
//! Used by the tests of every differentiable op in rlatte (run it in f64).

use candle_core::{DType, Tensor, Var};

use crate::error::{NnError, Result};

/// Outcome of [`check_gradients`].
#[derive(Debug, Clone, PartialEq)]
pub struct GradCheckReport {
    /// Largest `|analytic − numeric|` over the checked entries.
    pub max_abs_err: f64,
    /// Largest `|analytic − numeric| / max(1, |analytic|, |numeric|)`.
    pub max_rel_err: f64,
    /// Entries compared.
    pub checked: usize,
    /// Largest `|analytic|` seen (to make sure the check is not vacuous).
    pub max_abs_grad: f64,
}

/// Check the gradient of the scalar `f(inputs)` with respect to every var in
/// `inputs`, at up to `max_per_input` evenly spread entries of each, with
/// central differences of step `step`. The vars are restored afterwards.
pub fn check_gradients(
    inputs: &[Var],
    f: impl Fn() -> candle_core::Result<Tensor>,
    step: f64,
    max_per_input: usize,
) -> Result<GradCheckReport> {
    let loss = f()?;
    if loss.elem_count() != 1 {
        return Err(NnError::Shape {
            what: "gradient-check loss".into(),
            expected: "a scalar".into(),
            got: loss.dims().to_vec(),
        });
    }
    let grads = loss.sum_all()?.backward()?;
    let eval = || -> Result<f64> { Ok(f()?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
    let mut rep = GradCheckReport {
        max_abs_err: 0.0,
        max_rel_err: 0.0,
        checked: 0,
        max_abs_grad: 0.0,
    };
    for var in inputs {
        let n = var.elem_count();
        let analytic: Vec<f64> = match grads.get(var.as_tensor()) {
            Some(g) => g.flatten_all()?.to_dtype(DType::F64)?.to_vec1()?,
            None => vec![0.0; n],
        };
        let original = var.as_tensor().detach().copy()?;
        let base: Vec<f64> = original.flatten_all()?.to_dtype(DType::F64)?.to_vec1()?;
        let stride = n.div_ceil(max_per_input.max(1)).max(1);
        let set = |vals: &[f64]| -> Result<()> {
            let t = Tensor::from_slice(vals, var.shape(), var.device())?.to_dtype(var.dtype())?;
            var.set(&t)?;
            Ok(())
        };
        let mut vals = base.clone();
        for i in (0..n).step_by(stride) {
            vals[i] = base[i] + step;
            set(&vals)?;
            let fp = eval()?;
            vals[i] = base[i] - step;
            set(&vals)?;
            let fm = eval()?;
            vals[i] = base[i];
            let numeric = (fp - fm) / (2.0 * step);
            let a = analytic[i];
            let abs = (a - numeric).abs();
            rep.max_abs_err = rep.max_abs_err.max(abs);
            rep.max_rel_err = rep
                .max_rel_err
                .max(abs / 1f64.max(a.abs()).max(numeric.abs()));
            rep.max_abs_grad = rep.max_abs_grad.max(a.abs());
            rep.checked += 1;
        }
        var.set(&original)?;
    }
    Ok(rep)
}
