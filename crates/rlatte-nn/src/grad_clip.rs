//! [`clip_grad_norm`]: rescale a set of gradients so that their global L2
//! norm is at most a bound (TensorFlow's `clip_by_global_norm`, PyTorch's
//! `clip_grad_norm_`), applied to a [`GradStore`] before an optimizer step.

use candle_core::{backprop::GradStore, DType, Var};

use crate::error::{NnError, Result};

/// Global L2 norm of the gradients of `vars` in `grads` (variables without a
/// gradient count as zero), and, when it exceeds `max_norm`, every one of those
/// gradients multiplied by `max_norm / norm` in place. Returns the norm before
/// clipping. A non-finite norm leaves the gradients untouched (the caller
/// decides what a non-finite loss means) and is returned as is.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    if max_norm.is_nan() || max_norm <= 0.0 {
        return Err(NnError::config(
            "max_norm",
            format!("the gradient norm bound must be positive, got {max_norm}"),
        ));
    }
    let mut sq = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sq.sqrt();
    if norm.is_finite() && norm > max_norm {
        let scale = max_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn rescales_to_the_bound_only_above_it() {
        let dev = Device::Cpu;
        let a = Var::new(&[1.0f64, 2.0], &dev).unwrap();
        let b = Var::new(&[3.0f64], &dev).unwrap();
        let unused = Var::new(&[5.0f64], &dev).unwrap();
        // loss = 3a₀ + 4a₁ + 12b → gradients (3, 4) and (12): norm 13.
        let loss = ((a.as_tensor() * Tensor::new(&[3.0f64, 4.0], &dev).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            + (b.as_tensor() * 12.0).unwrap().sum_all().unwrap())
        .unwrap();
        let vars = [a.clone(), b.clone(), unused];
        let mut grads = loss.backward().unwrap();
        let norm = clip_grad_norm(&mut grads, &vars, 100.0).unwrap();
        assert!((norm - 13.0).abs() < 1e-12);
        assert_eq!(
            grads.get(a.as_tensor()).unwrap().to_vec1::<f64>().unwrap(),
            vec![3.0, 4.0]
        );
        let norm = clip_grad_norm(&mut grads, &vars, 6.5).unwrap();
        assert!((norm - 13.0).abs() < 1e-12);
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        let gb = grads.get(b.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        assert!(
            (ga[0] - 1.5).abs() < 1e-12
                && (ga[1] - 2.0).abs() < 1e-12
                && (gb[0] - 6.0).abs() < 1e-12
        );
        assert!(clip_grad_norm(&mut grads, &vars, 0.0).is_err());
    }
}
