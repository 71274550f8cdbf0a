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
pub fn soft_update_prefix(target: &ParamGroup, source: &ParamGroup, tau: f64, prefix: &str) -> Result<()> {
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
        return Err(NnError::config("tau", format!("must be in [0, 1], got {tau}")));
    }
    let t: Vec<_> = target.named_vars().into_iter().filter(|(n, _)| keep(n)).collect();
    let s: Vec<_> = source.named_vars().into_iter().filter(|(n, _)| keep(n)).collect();
    check_names(t.iter().map(|(n, _)| n.as_str()), s.iter().map(|(n, _)| n.as_str()))?;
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
        let src = sv.as_tensor().detach().to_dtype(tv.dtype())?;
        let new = ((src * tau)? + (tv.as_tensor().detach() * (1.0 - tau))?)?;
        tv.set(&new)?;
    }
    Ok(())
}
