//! [`Adam`]: the Adam optimizer exactly as `torch.optim.Adam` with
//! `weight_decay = 0` (explicit betas and eps, bias correction, a step count
//! per parameter), with its state exportable as named tensors for checkpoints.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::params::{check_names, ParamGroup};

/// Hyperparameters of [`Adam`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// β₁, the decay of the first-moment average.
    pub beta1: f64,
    /// β₂, the decay of the second-moment average.
    pub beta2: f64,
    /// ε added to the denominator.
    pub eps: f64,
}

impl Default for AdamConfig {
    /// torch's defaults: lr 1e-3, betas (0.9, 0.999), eps 1e-8.
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

impl AdamConfig {
    fn validate(&self) -> Result<()> {
        if !(self.lr >= 0.0 && self.lr.is_finite()) {
            return Err(NnError::config("lr", format!("must be finite and >= 0, got {}", self.lr)));
        }
        if !(0.0..1.0).contains(&self.beta1) {
            return Err(NnError::config("beta1", format!("must be in [0, 1), got {}", self.beta1)));
        }
        if !(0.0..1.0).contains(&self.beta2) {
            return Err(NnError::config("beta2", format!("must be in [0, 1), got {}", self.beta2)));
        }
        if !(self.eps >= 0.0) {
            return Err(NnError::config("eps", format!("must be >= 0, got {}", self.eps)));
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    step: u64,
}

/// Adam over a fixed list of named variables.
///
/// Each `step` updates the variables that have a gradient in the store and
/// leaves the others (and their step count) untouched, like torch does for
/// parameters whose `.grad` is `None`.
#[derive(Debug, Clone)]
pub struct Adam {
    slots: Vec<Slot>,
    cfg: AdamConfig,
}

impl Adam {
    /// Optimise every variable of `group` (build the model first).
    pub fn new(group: &ParamGroup, cfg: AdamConfig) -> Result<Self> {
        Self::from_named_vars(group.named_vars(), cfg)
    }

    /// Optimise the given named variables.
    pub fn from_named_vars(vars: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        cfg.validate()?;
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let m = var.zeros_like()?;
                let v = var.zeros_like()?;
                Ok(Slot { name, var, m, v, step: 0 })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { slots, cfg })
    }

    /// The hyperparameters.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// The learning rate.
    pub fn learning_rate(&self) -> f64 {
        self.cfg.lr
    }

    /// Change the learning rate.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Names of the optimised variables, in order.
    pub fn names(&self) -> Vec<String> {
        self.slots.iter().map(|s| s.name.clone()).collect()
    }

    /// One Adam step from the gradients in `grads`:
    /// `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
    /// `p ← p − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε)`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let AdamConfig { lr, beta1, beta2, eps } = self.cfg;
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            slot.step += 1;
            let t = slot.step as f64;
            let m = ((&slot.m * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let bc1 = 1.0 - beta1.powf(t);
            let bc2 = 1.0 - beta2.powf(t);
            let denom = ((v.sqrt()? / bc2.sqrt())? + eps)?;
            let update = (m.div(&denom)? * (lr / bc1))?;
            let new = slot.var.as_tensor().sub(&update)?;
            slot.var.set(&new)?;
            slot.m = m;
            slot.v = v;
        }
        Ok(())
    }

    /// `loss.backward()` then [`Adam::step`].
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// The optimizer state as named tensors: `<name>.m`, `<name>.v` (same shape
    /// as the parameter) and `<name>.step` (an i64 scalar) for every parameter.
    pub fn state_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for s in &self.slots {
            out.insert(format!("{}.m", s.name), s.m.copy()?);
            out.insert(format!("{}.v", s.name), s.v.copy()?);
            out.insert(
                format!("{}.step", s.name),
                Tensor::new(s.step as i64, s.var.device())?,
            );
        }
        Ok(out)
    }

    /// Restore the state written by [`Adam::state_tensors`]; the names and
    /// shapes must match exactly (errors name the culprits).
    pub fn load_state_tensors(&mut self, state: &BTreeMap<String, Tensor>) -> Result<()> {
        let expected: Vec<String> = self
            .slots
            .iter()
            .flat_map(|s| [format!("{}.m", s.name), format!("{}.v", s.name), format!("{}.step", s.name)])
            .collect();
        check_names(expected.iter().map(String::as_str), state.keys().map(String::as_str))?;
        let mut new = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            let m = &state[&format!("{}.m", s.name)];
            let v = &state[&format!("{}.v", s.name)];
            for (key, t) in [("m", m), ("v", v)] {
                if t.dims() != s.var.dims() {
                    return Err(NnError::ParamShape {
                        name: format!("{}.{key}", s.name),
                        expected: s.var.dims().to_vec(),
                        got: t.dims().to_vec(),
                    });
                }
            }
            let step_t = &state[&format!("{}.step", s.name)];
            let step = step_t.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?;
            let step = match step.as_slice() {
                [x] if *x >= 0 => *x as u64,
                _ => {
                    return Err(NnError::ParamShape {
                        name: format!("{}.step", s.name),
                        expected: vec![],
                        got: step_t.dims().to_vec(),
                    })
                }
            };
            let dt = s.var.dtype();
            let dev = s.var.device();
            new.push((m.to_dtype(dt)?.to_device(dev)?, v.to_dtype(dt)?.to_device(dev)?, step));
        }
        for (slot, (m, v, step)) in self.slots.iter_mut().zip(new) {
            slot.m = m;
            slot.v = v;
            slot.step = step;
        }
        Ok(())
    }
}
