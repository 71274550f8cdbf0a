//! Polyak (soft) target updates `target ← τ·source + (1−τ)·target` between two
//! [`ParamGroup`]s, pairing parameters by name.

use crate::error::{NnError, Result};
use crate::params::{check_names, ParamGroup};

/// Soft-update every parameter of `target` from the same-named parameter of
/// `source`. Errors (before changing anything) if the name sets differ, a shape
/// differs, or τ is outside [0, 1].
pub fn soft_update(target: &ParamGroup, source: &ParamGroup, tau: f64) -> Result<()> {
    soft_update_filtered(target, source, tau, |_| true)
}

/// [`soft_update`] restricted to the parameters whose name starts with `prefix`
/// (on both sides), e.g. `"encoder."` with τ_enc and `"q1."` with τ.
pub fn soft_update_prefix(
    target: &ParamGroup,
    source: &ParamGroup,
    tau: f64,
    prefix: &str,
) -> Result<()> {
    soft_update_filtered(target, source, tau, |n| n.starts_with(prefix))
}

/// [`soft_update`] restricted to the parameters for which `keep(name)` holds.
pub fn soft_update_filtered(
    target: &ParamGroup,
    source: &ParamGroup,
    tau: f64,
    keep: impl Fn(&str) -> bool,
) -> Result<()> {
    if !(0.0..=1.0).contains(&tau) {
        return Err(NnError::config(
            "tau",
            format!("must be in [0, 1], got {tau}"),
        ));
    }
    let t: Vec<_> = target
        .named_vars()
        .into_iter()
        .filter(|(n, _)| keep(n))
        .collect();
    let s: Vec<_> = source
        .named_vars()
        .into_iter()
        .filter(|(n, _)| keep(n))
        .collect();
    check_names(
        t.iter().map(|(n, _)| n.as_str()),
        s.iter().map(|(n, _)| n.as_str()),
    )?;
    // Both lists are sorted by name and hold the same names: zip pairs them.
    for ((name, tv), (_, sv)) in t.iter().zip(s.iter()) {
        if tv.dims() != sv.dims() {
            return Err(NnError::ParamShape {
                name: name.clone(),
                expected: tv.dims().to_vec(),
                got: sv.dims().to_vec(),
            });
        }
    }
    for ((_, tv), (_, sv)) in t.iter().zip(s.iter()) {
        if tv.as_tensor().id() == sv.as_tensor().id() {
            // The very same variable on both sides: the update is the identity
            // (and an in-place kernel must not read and write one buffer).
            continue;
        }
        if crate::kernels::polyak_tensors(tv.as_tensor(), &sv.as_tensor().detach(), tau as f32)? {
            continue;
        }
        let src = sv.as_tensor().detach().to_dtype(tv.dtype())?;
        let new = ((src * tau)? + (tv.as_tensor().detach() * (1.0 - tau))?)?;
        tv.set(&new)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};

    fn group(vals: &[(&str, &[f64])]) -> ParamGroup {
        let g = ParamGroup::with_dtype(0, DType::F64, &Device::Cpu);
        for (name, v) in vals {
            let t = crate::init::zeros(&g.vb(), &[v.len()], name).unwrap();
            g.get(name)
                .unwrap()
                .set(&Tensor::new(*v, &Device::Cpu).unwrap())
                .unwrap();
            drop(t);
        }
        g
    }

    fn val(g: &ParamGroup, n: &str) -> Vec<f64> {
        g.get(n).unwrap().as_tensor().to_vec1::<f64>().unwrap()
    }

    #[test]
    fn soft_update_mixes_by_name() {
        let target = group(&[("a", &[0.0, 10.0]), ("b", &[1.0])]);
        let source = group(&[("b", &[3.0]), ("a", &[1.0, 0.0])]);
        soft_update(&target, &source, 0.25).unwrap();
        assert_eq!(val(&target, "a"), vec![0.25, 7.5]);
        assert_eq!(val(&target, "b"), vec![1.5]);
        assert_eq!(val(&source, "a"), vec![1.0, 0.0]);
    }

    #[test]
    fn prefix_updates_only_matching_names() {
        let target = group(&[("encoder.w", &[0.0]), ("q1.w", &[0.0])]);
        let source = group(&[("encoder.w", &[1.0]), ("q1.w", &[1.0])]);
        soft_update_prefix(&target, &source, 0.5, "encoder.").unwrap();
        assert_eq!(val(&target, "encoder.w"), vec![0.5]);
        assert_eq!(val(&target, "q1.w"), vec![0.0]);
    }

    #[test]
    fn mismatches_are_errors_and_change_nothing() {
        let target = group(&[("a", &[0.0]), ("b", &[0.0])]);
        let source = group(&[("a", &[1.0]), ("c", &[1.0])]);
        match soft_update(&target, &source, 0.5) {
            Err(NnError::NameMismatch {
                missing,
                unexpected,
            }) => {
                assert_eq!(missing, vec!["b".to_string()]);
                assert_eq!(unexpected, vec!["c".to_string()]);
            }
            other => panic!("expected a name mismatch, got {other:?}"),
        }
        assert_eq!(val(&target, "a"), vec![0.0]);
        let source = group(&[("a", &[1.0, 2.0]), ("b", &[1.0])]);
        assert!(matches!(
            soft_update(&target, &source, 0.5),
            Err(NnError::ParamShape { .. })
        ));
        assert_eq!(val(&target, "b"), vec![0.0]);
        let source = group(&[("a", &[1.0]), ("b", &[1.0])]);
        assert!(soft_update(&target, &source, 1.5).is_err());
    }

    #[test]
    fn f32_groups_and_self_update() {
        let dev = Device::Cpu;
        let mk = |v: f32| {
            let g = ParamGroup::new(0, &dev);
            crate::init::constant(&g.vb(), &[5000], "w", v as f64).unwrap();
            g
        };
        let (t, s) = (mk(0.0), mk(2.0));
        soft_update(&t, &s, 0.05).unwrap();
        let v = t.get("w").unwrap().as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| (x - 0.1).abs() < 1e-6));
        // A group updated from itself is unchanged (and does not deadlock).
        soft_update(&s, &s, 0.5).unwrap();
        let v = s.get("w").unwrap().as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| *x == 2.0));
    }
}
