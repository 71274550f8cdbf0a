//! [`GruCell`]: one step of a gated recurrent unit, in the "reset after"
//! form that Keras' `GRUCell` (the default since TF 2) and PyTorch's `GRUCell`
//! both compute, as Dreamer's recurrent state-space model uses it.
//!
//! With gates in the order update `z`, reset `r`, candidate `n`:
//!
//! ```text
//! [z_x, r_x, n_x] = x Wᵢᵀ + bᵢ        [z_h, r_h, n_h] = h Wₕᵀ + bₕ
//! z = σ(z_x + z_h)   r = σ(r_x + r_h)   n = tanh(n_x + r ⊙ n_h)
//! h' = z ⊙ h + (1 − z) ⊙ n
//! ```
//!
//! Initialisation follows Keras: Glorot-uniform input weights, orthogonal
//! recurrent weights, zero biases.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::init::WeightInit;
use crate::kernels::Kernels;
use crate::linear::{Linear, LinearConfig};

/// Configuration of a [`GruCell`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GruCellConfig {
    /// Input features.
    pub input_dim: usize,
    /// Size of the hidden state.
    pub hidden_dim: usize,
    /// Which kernels compute the two products ([`LinearConfig::kernels`]).
    pub kernels: Kernels,
}

impl Default for GruCellConfig {
    fn default() -> Self {
        Self {
            input_dim: 200,
            hidden_dim: 200,
            kernels: Kernels::Fast,
        }
    }
}

/// A GRU cell; parameters `input.{weight,bias}` (`[3H, I]`, `[3H]`) and
/// `hidden.{weight,bias}` (`[3H, H]`, `[3H]`), gates stacked as `z, r, n`.
#[derive(Debug, Clone)]
pub struct GruCell {
    input: Linear,
    hidden: Linear,
    hidden_dim: usize,
    kernels: Kernels,
}

impl GruCell {
    /// Build (or reuse from `vb`) the parameters.
    pub fn new(cfg: &GruCellConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.input_dim == 0 || cfg.hidden_dim == 0 {
            return Err(NnError::config(
                "input_dim/hidden_dim",
                format!(
                    "GRU cell {} -> {} has a zero size",
                    cfg.input_dim, cfg.hidden_dim
                ),
            ));
        }
        let input = Linear::new(
            &LinearConfig {
                init: WeightInit::GlorotUniform,
                kernels: cfg.kernels,
                ..LinearConfig::new(cfg.input_dim, 3 * cfg.hidden_dim)
            },
            vb.pp("input"),
        )?;
        let hidden = Linear::new(
            &LinearConfig {
                kernels: cfg.kernels,
                ..LinearConfig::new(cfg.hidden_dim, 3 * cfg.hidden_dim)
            },
            vb.pp("hidden"),
        )?;
        Ok(Self {
            input,
            hidden,
            hidden_dim: cfg.hidden_dim,
            kernels: cfg.kernels,
        })
    }

    /// Size of the hidden state.
    pub fn hidden_dim(&self) -> usize {
        self.hidden_dim
    }

    /// The same cell with its parameters detached ([`Linear::detached`]):
    /// gradients reach its input and hidden state, none its parameters.
    pub fn detached(&self) -> Self {
        Self {
            input: self.input.detached(),
            hidden: self.hidden.detached(),
            hidden_dim: self.hidden_dim,
            kernels: self.kernels,
        }
    }

    /// One step: `x: [B, I]`, `h: [B, H]` → `h': [B, H]`; the gates run
    /// as one fused op on the fast CPU path ([`crate::kernels::gru_update`]).
    pub fn step(&self, x: &Tensor, h: &Tensor) -> candle_core::Result<Tensor> {
        let gx = self.input.forward(x)?;
        let gh = self.hidden.forward(h)?;
        crate::kernels::gru_update(&gx, &gh, h, self.kernels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamGroup;
    use crate::test_util::randn;
    use candle_core::{DType, Device, Var};

    fn sigmoid(v: f64) -> f64 {
        1.0 / (1.0 + (-v).exp())
    }

    #[test]
    fn one_step_equals_an_f64_hand_computation() {
        let dev = Device::Cpu;
        let g = ParamGroup::with_dtype(11, DType::F64, &dev);
        let (i, hd, b) = (4, 3, 2);
        let cell = GruCell::new(
            &GruCellConfig {
                input_dim: i,
                hidden_dim: hd,
                ..GruCellConfig::default()
            },
            g.vb(),
        )
        .unwrap();
        // Non-zero biases so that every term is exercised.
        for name in ["input.bias", "hidden.bias"] {
            let v = g.get(name).unwrap();
            v.set(&randn(name.len() as u64, 0f64, 0.5, 3 * hd, &dev))
                .unwrap();
        }
        let x = randn(1, 0f64, 1.0, (b, i), &dev);
        let h = randn(2, 0f64, 1.0, (b, hd), &dev);
        let got = cell.step(&x, &h).unwrap().to_vec2::<f64>().unwrap();
        let wi = g.get("input.weight").unwrap().to_vec2::<f64>().unwrap();
        let bi = g.get("input.bias").unwrap().to_vec1::<f64>().unwrap();
        let wh = g.get("hidden.weight").unwrap().to_vec2::<f64>().unwrap();
        let bh = g.get("hidden.bias").unwrap().to_vec1::<f64>().unwrap();
        let (xv, hv) = (x.to_vec2::<f64>().unwrap(), h.to_vec2::<f64>().unwrap());
        for r in 0..b {
            let gx: Vec<f64> = (0..3 * hd)
                .map(|o| bi[o] + (0..i).map(|k| wi[o][k] * xv[r][k]).sum::<f64>())
                .collect();
            let gh: Vec<f64> = (0..3 * hd)
                .map(|o| bh[o] + (0..hd).map(|k| wh[o][k] * hv[r][k]).sum::<f64>())
                .collect();
            for j in 0..hd {
                let z = sigmoid(gx[j] + gh[j]);
                let rr = sigmoid(gx[hd + j] + gh[hd + j]);
                let n = (gx[2 * hd + j] + rr * gh[2 * hd + j]).tanh();
                let want = z * hv[r][j] + (1.0 - z) * n;
                assert!((got[r][j] - want).abs() < 1e-12, "{} vs {want}", got[r][j]);
            }
        }
    }

    #[test]
    fn a_detached_cell_passes_the_same_state_gradients_and_none_to_its_parameters() {
        let dev = Device::Cpu;
        let g = ParamGroup::new(4, &dev);
        let cell = GruCell::new(
            &GruCellConfig {
                input_dim: 5,
                hidden_dim: 4,
                ..GruCellConfig::default()
            },
            g.vb(),
        )
        .unwrap();
        let x = Var::from_tensor(&randn(8, 0f32, 1.0, (3, 5), &dev)).unwrap();
        let h = Var::from_tensor(&randn(9, 0f32, 1.0, (3, 4), &dev)).unwrap();
        let values = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let grads = |c: &GruCell| {
            let out = c.step(x.as_tensor(), h.as_tensor()).unwrap();
            out.sqr().unwrap().sum_all().unwrap().backward().unwrap()
        };
        let (live, frozen) = (grads(&cell), grads(&cell.detached()));
        for v in [&x, &h] {
            let (a, b) = (live.get(v.as_tensor()), frozen.get(v.as_tensor()));
            assert_eq!(values(a.unwrap()), values(b.unwrap()));
        }
        assert_eq!(g.vars().len(), 4);
        for v in g.vars() {
            assert!(live.get(v.as_tensor()).is_some());
            assert!(frozen.get(v.as_tensor()).is_none());
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let g = ParamGroup::with_dtype(5, DType::F64, &dev);
        let cell = GruCell::new(
            &GruCellConfig {
                input_dim: 5,
                hidden_dim: 4,
                ..GruCellConfig::default()
            },
            g.vb(),
        )
        .unwrap();
        let x = Var::from_tensor(&randn(3, 0f64, 1.0, (3, 5), &dev)).unwrap();
        let h = Var::from_tensor(&randn(4, 0f64, 1.0, (3, 4), &dev)).unwrap();
        let target = randn(6, 0f64, 1.0, (3, 4), &dev);
        let mut vars = vec![x.clone(), h.clone()];
        vars.extend(g.vars());
        let report = crate::gradcheck::check_gradients(
            &vars,
            || {
                // Two steps, so the recurrence itself is differentiated.
                let h1 = cell.step(x.as_tensor(), h.as_tensor())?;
                let h2 = cell.step(x.as_tensor(), &h1)?;
                (h2 - &target)?.sqr()?.sum_all()
            },
            1e-6,
            40,
        )
        .unwrap();
        assert!(report.max_rel_err < 1e-6, "{report:?}");
        assert!(report.max_abs_grad > 0.05, "{report:?}");
        assert!(GruCell::new(
            &GruCellConfig {
                input_dim: 0,
                hidden_dim: 2,
                ..GruCellConfig::default()
            },
            g.vb()
        )
        .is_err());
    }
}
