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
            return Err(NnError::config(
                "lr",
                format!("must be finite and >= 0, got {}", self.lr),
            ));
        }
        if !(0.0..1.0).contains(&self.beta1) {
            return Err(NnError::config(
                "beta1",
                format!("must be in [0, 1), got {}", self.beta1),
            ));
        }
        if !(0.0..1.0).contains(&self.beta2) {
            return Err(NnError::config(
                "beta2",
                format!("must be in [0, 1), got {}", self.beta2),
            ));
        }
        if self.eps.is_nan() || self.eps < 0.0 {
            return Err(NnError::config(
                "eps",
                format!("must be >= 0, got {}", self.eps),
            ));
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
                Ok(Slot {
                    name,
                    var,
                    m,
                    v,
                    step: 0,
                })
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
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.cfg;
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            slot.step += 1;
            let t = slot.step as f64;
            let bc1 = 1.0 - beta1.powf(t);
            let bc2 = 1.0 - beta2.powf(t);
            // Fast path: the fused in-place kernel (same formula) for contiguous
            // f32 CPU tensors; it declines (Ok(false)) anything else.
            let fused = crate::kernels::AdamStep {
                lr: lr as f32,
                beta1: beta1 as f32,
                beta2: beta2 as f32,
                eps: eps as f32,
                bias_correction1: bc1 as f32,
                bias_correction2: bc2 as f32,
            };
            if crate::kernels::adam_step_tensors(
                slot.var.as_tensor(),
                &g.contiguous()?,
                &slot.m,
                &slot.v,
                &fused,
            )? {
                continue;
            }
            let m = ((&slot.m * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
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
            .flat_map(|s| {
                [
                    format!("{}.m", s.name),
                    format!("{}.v", s.name),
                    format!("{}.step", s.name),
                ]
            })
            .collect();
        check_names(
            expected.iter().map(String::as_str),
            state.keys().map(String::as_str),
        )?;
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
            let step = step_t
                .to_dtype(DType::I64)?
                .flatten_all()?
                .to_vec1::<i64>()?;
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
            // Fresh copies: the fused kernel updates m and v in place and must
            // never write into the caller's tensors.
            new.push((
                m.to_dtype(dt)?.to_device(dev)?.copy()?,
                v.to_dtype(dt)?.to_device(dev)?.copy()?,
                step,
            ));
        }
        for (slot, (m, v, step)) in self.slots.iter_mut().zip(new) {
            slot.m = m;
            slot.v = v;
            slot.step = step;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Scalar Adam as torch.optim.Adam computes it.
    fn reference(p0: f64, grads: &[f64], c: AdamConfig) -> f64 {
        let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
        for (t, g) in grads.iter().enumerate() {
            let t = (t + 1) as i32;
            m = c.beta1 * m + (1.0 - c.beta1) * g;
            v = c.beta2 * v + (1.0 - c.beta2) * g * g;
            let bc1 = 1.0 - c.beta1.powi(t);
            let bc2 = 1.0 - c.beta2.powi(t);
            p -= c.lr / bc1 * m / (v.sqrt() / bc2.sqrt() + c.eps);
        }
        p
    }

    fn group(dev: &Device) -> ParamGroup {
        let g = ParamGroup::with_dtype(0, DType::F64, dev);
        crate::init::constant(&g.vb(), &[3], "w", 1.0).unwrap();
        crate::init::constant(&g.vb(), &[2], "unused", 1.0).unwrap();
        g
    }

    #[test]
    fn matches_torch_adam_on_a_quadratic() {
        let dev = Device::Cpu;
        let g = group(&dev);
        let cfg = AdamConfig {
            lr: 0.05,
            beta1: 0.5,
            beta2: 0.9,
            eps: 1e-8,
        };
        let mut opt = Adam::new(&g, cfg).unwrap();
        let w = g.get("w").unwrap();
        let target = Tensor::new(&[3.0f64, -1.0, 0.5], &dev).unwrap();
        let mut grads_seen = vec![vec![]; 3];
        for _ in 0..5 {
            let cur = w.as_tensor().to_vec1::<f64>().unwrap();
            for i in 0..3 {
                grads_seen[i].push(2.0 * (cur[i] - [3.0, -1.0, 0.5][i]));
            }
            let loss = (w.as_tensor() - &target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let got = w.as_tensor().to_vec1::<f64>().unwrap();
        for i in 0..3 {
            let want = reference(1.0, &grads_seen[i], cfg);
            assert!((got[i] - want).abs() < 1e-12, "{i}: {} vs {want}", got[i]);
            assert!((got[i] - 1.0).abs() > 0.1);
        }
        // The parameter without gradient was not touched and has step 0.
        assert_eq!(
            g.get("unused")
                .unwrap()
                .as_tensor()
                .to_vec1::<f64>()
                .unwrap(),
            vec![1.0, 1.0]
        );
        let st = opt.state_tensors().unwrap();
        assert_eq!(st["unused.step"].to_scalar::<i64>().unwrap(), 0);
        assert_eq!(st["w.step"].to_scalar::<i64>().unwrap(), 5);
    }

    #[test]
    fn state_round_trip_continues_identically() {
        let dev = Device::Cpu;
        let run = |restore: bool| {
            let g = group(&dev);
            let mut opt = Adam::new(&g, AdamConfig::default()).unwrap();
            let w = g.get("w").unwrap();
            let step = |opt: &mut Adam| {
                let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
                opt.backward_step(&loss).unwrap();
            };
            step(&mut opt);
            step(&mut opt);
            if restore {
                let st = opt.state_tensors().unwrap();
                opt = Adam::new(&g, AdamConfig::default()).unwrap();
                opt.load_state_tensors(&st).unwrap();
            }
            step(&mut opt);
            w.as_tensor().to_vec1::<f64>().unwrap()
        };
        let a = run(false);
        let b = run(true);
        assert_eq!(a, b);
        // A fresh optimizer (bias correction restarting) would give another value.
        let g = group(&dev);
        let mut opt = Adam::new(&g, AdamConfig::default()).unwrap();
        let w = g.get("w").unwrap();
        for _ in 0..2 {
            opt.backward_step(&w.as_tensor().sqr().unwrap().sum_all().unwrap())
                .unwrap();
        }
        opt = Adam::new(&g, AdamConfig::default()).unwrap();
        opt.backward_step(&w.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
        assert_ne!(w.as_tensor().to_vec1::<f64>().unwrap(), a);
    }

    #[test]
    fn bad_config_and_bad_state_are_errors() {
        let dev = Device::Cpu;
        let g = group(&dev);
        assert!(Adam::new(
            &g,
            AdamConfig {
                beta1: 1.0,
                ..AdamConfig::default()
            }
        )
        .is_err());
        assert!(Adam::new(
            &g,
            AdamConfig {
                lr: f64::NAN,
                ..AdamConfig::default()
            }
        )
        .is_err());
        let mut opt = Adam::new(&g, AdamConfig::default()).unwrap();
        let mut st = opt.state_tensors().unwrap();
        st.remove("w.m");
        let e = opt.load_state_tensors(&st).unwrap_err().to_string();
        assert!(e.contains("w.m"), "{e}");
        let mut st = opt.state_tensors().unwrap();
        st.insert("w.m".into(), Tensor::zeros(4, DType::F64, &dev).unwrap());
        assert!(matches!(
            opt.load_state_tensors(&st),
            Err(NnError::ParamShape { .. })
        ));
    }

    #[test]
    fn f32_fused_path_matches_the_reference_and_state_is_not_aliased() {
        let dev = Device::Cpu;
        let g = ParamGroup::new(0, &dev);
        crate::init::constant(&g.vb(), &[3], "w", 1.0).unwrap();
        let cfg = AdamConfig {
            lr: 0.05,
            beta1: 0.5,
            beta2: 0.9,
            eps: 1e-8,
        };
        let mut opt = Adam::new(&g, cfg).unwrap();
        let w = g.get("w").unwrap();
        let target = Tensor::new(&[3.0f32, -1.0, 0.5], &dev).unwrap();
        let mut seen = vec![vec![]; 3];
        for _ in 0..4 {
            let cur = w.as_tensor().to_vec1::<f32>().unwrap();
            for i in 0..3 {
                seen[i].push(2.0 * (cur[i] as f64 - [3.0, -1.0, 0.5][i]));
            }
            let loss = (w.as_tensor() - &target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        for i in 0..3 {
            let want = reference(1.0, &seen[i], cfg);
            assert!(
                (got[i] as f64 - want).abs() < 1e-5,
                "{i}: {} vs {want}",
                got[i]
            );
        }
        // Loading a state and stepping leaves the loaded tensors untouched.
        let st = opt.state_tensors().unwrap();
        let m_before = st["w.m"].to_vec1::<f32>().unwrap();
        let mut opt2 = Adam::new(&g, cfg).unwrap();
        opt2.load_state_tensors(&st).unwrap();
        opt2.backward_step(&w.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
        assert_eq!(st["w.m"].to_vec1::<f32>().unwrap(), m_before);
        assert_ne!(
            opt2.state_tensors().unwrap()["w.m"]
                .to_vec1::<f32>()
                .unwrap(),
            m_before
        );
    }
}
