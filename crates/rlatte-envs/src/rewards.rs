//! Soft-indicator reward helpers: a port of dm_control's `rewards.tolerance`
//! (dm_control 1.0.50, `dm_control/utils/rewards.py`) with the sigmoids the
//! seven tasks use (gaussian, linear, quadratic).
//!
//! [`tolerance`] returns 1 where `lower <= x <= upper`; outside, with
//! `margin == 0` it returns 0, and with `margin > 0` it returns `sigmoid(d)`
//! where `d` is the distance to the nearest bound divided by `margin` and the
//! sigmoid is scaled so that `sigmoid(1) == value_at_margin`.
//!
//! [`Tolerance`] validates the parameters once (the tasks build theirs at
//! construction) so that evaluating it in the step loop cannot fail.

use crate::error::EnvError;

/// dm_control's default `value_at_margin` (0.1).
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

/// Shape of the fall-off outside the bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sigmoid {
    /// `exp(-0.5 (d s)^2)` with `s = sqrt(-2 ln v)`; needs `0 < v < 1`.
    Gaussian,
    /// `1 - d s` while `|d s| < 1`, else 0, with `s = 1 - v`; needs `0 <= v < 1`.
    Linear,
    /// `1 - (d s)^2` while `|d s| < 1`, else 0, with `s = sqrt(1 - v)`; needs `0 <= v < 1`.
    Quadratic,
}

impl Sigmoid {
    /// The scale making `sigmoid(1) == value_at_1`, after checking `value_at_1`'s domain.
    fn scale(self, value_at_1: f64) -> Result<f64, EnvError> {
        match self {
            Sigmoid::Gaussian => {
                if !(value_at_1 > 0.0 && value_at_1 < 1.0) {
                    return Err(EnvError::InvalidArgument(format!(
                        "gaussian sigmoid needs 0 < value_at_margin < 1, got {value_at_1}"
                    )));
                }
                Ok((-2.0 * value_at_1.ln()).sqrt())
            }
            Sigmoid::Linear | Sigmoid::Quadratic => {
                if !(0.0..1.0).contains(&value_at_1) {
                    return Err(EnvError::InvalidArgument(format!(
                        "{self:?} sigmoid needs 0 <= value_at_margin < 1, got {value_at_1}"
                    )));
                }
                Ok(match self {
                    Sigmoid::Linear => 1.0 - value_at_1,
                    _ => (1.0 - value_at_1).sqrt(),
                })
            }
        }
    }

    /// Evaluate the scaled sigmoid at `x` (1 at `x == 0`).
    #[inline]
    fn eval_scaled(self, x: f64, scale: f64) -> f64 {
        let sx = x * scale;
        match self {
            Sigmoid::Gaussian => (-0.5 * (sx * sx)).exp(),
            Sigmoid::Linear => {
                if sx.abs() < 1.0 {
                    1.0 - sx
                } else {
                    0.0
                }
            }
            Sigmoid::Quadratic => {
                if sx.abs() < 1.0 {
                    1.0 - sx * sx
                } else {
                    0.0
                }
            }
        }
    }
}

/// A validated `rewards.tolerance` with fixed bounds, margin and sigmoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    lower: f64,
    upper: f64,
    margin: f64,
    sigmoid: Sigmoid,
    scale: f64,
}

impl Tolerance {
    /// Build a tolerance; errors where dm_control raises `ValueError`
    /// (`lower > upper`, negative margin, `value_at_margin` outside the
    /// sigmoid's domain) and on NaN parameters.
    pub fn new(
        bounds: (f64, f64),
        margin: f64,
        sigmoid: Sigmoid,
        value_at_margin: f64,
    ) -> Result<Self, EnvError> {
        let (lower, upper) = bounds;
        if lower.is_nan() || upper.is_nan() || lower > upper {
            return Err(EnvError::InvalidArgument(format!(
                "tolerance bounds must satisfy lower <= upper, got ({lower}, {upper})"
            )));
        }
        if margin.is_nan() || margin < 0.0 {
            return Err(EnvError::InvalidArgument(format!(
                "tolerance margin must be non-negative, got {margin}"
            )));
        }
        // dm_control checks value_at_margin only when the sigmoid is used.
        let scale = if margin > 0.0 {
            sigmoid.scale(value_at_margin)?
        } else {
            0.0
        };
        Ok(Self {
            lower,
            upper,
            margin,
            sigmoid,
            scale,
        })
    }

    /// dm_control's defaults: `bounds = (0, 0)`, gaussian, `value_at_margin = 0.1`,
    /// with the given margin.
    pub fn with_margin(margin: f64) -> Result<Self, EnvError> {
        Self::new(
            (0.0, 0.0),
            margin,
            Sigmoid::Gaussian,
            DEFAULT_VALUE_AT_MARGIN,
        )
    }

    /// The soft indicator at `x`, in `[0, 1]` (NaN propagates as in dm_control
    /// when `margin > 0`; with `margin == 0` NaN gives 0).
    #[inline]
    pub fn eval(&self, x: f64) -> f64 {
        let in_bounds = self.lower <= x && x <= self.upper;
        if in_bounds {
            return 1.0;
        }
        if self.margin == 0.0 {
            return 0.0;
        }
        let d = if x < self.lower {
            self.lower - x
        } else {
            x - self.upper
        } / self.margin;
        self.sigmoid.eval_scaled(d, self.scale)
    }
}

/// One-shot `rewards.tolerance(x, bounds, margin, sigmoid, value_at_margin)`.
pub fn tolerance(
    x: f64,
    bounds: (f64, f64),
    margin: f64,
    sigmoid: Sigmoid,
    value_at_margin: f64,
) -> Result<f64, EnvError> {
    Ok(Tolerance::new(bounds, margin, sigmoid, value_at_margin)?.eval(x))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() <= 1e-12, "{a} != {b}");
    }

    // Expected values computed by hand (and checked with numpy against
    // dm_control 1.0.50's rewards.tolerance) for margin 1, bounds (0, 0).
    #[test]
    fn gaussian_at_zero_one_and_between() {
        let t = Tolerance::with_margin(1.0).unwrap();
        close(t.eval(0.0), 1.0);
        close(t.eval(1.0), 0.1);
        close(t.eval(-1.0), 0.1);
        // exp(-0.5 * 0.25 * 2 ln 10) = 10^-0.25
        close(t.eval(0.5), 10f64.powf(-0.25));
        // d = 2: 10^-4
        close(t.eval(2.0), 1e-4);
        // margin 2: d = 0.5 at x = 1
        let t2 = Tolerance::with_margin(2.0).unwrap();
        close(t2.eval(1.0), 10f64.powf(-0.25));
    }

    #[test]
    fn linear_at_zero_one_and_between() {
        // walker move reward: bounds (1, inf), margin 0.5, value 0.5
        let t = Tolerance::new((1.0, f64::INFINITY), 0.5, Sigmoid::Linear, 0.5).unwrap();
        close(t.eval(5.0), 1.0);
        close(t.eval(1.0), 1.0);
        close(t.eval(0.5), 0.5); // d = 1
        close(t.eval(0.75), 0.75); // d = 0.5
        close(t.eval(0.0), 0.0); // d = 2, scaled 1 -> 0
        close(t.eval(-3.0), 0.0);
        // cheetah: bounds (10, inf), margin 10, value 0: linear ramp 0..1
        let c = Tolerance::new((10.0, f64::INFINITY), 10.0, Sigmoid::Linear, 0.0).unwrap();
        close(c.eval(0.0), 0.0); // d = 1
        close(c.eval(2.5), 0.25);
        close(c.eval(7.0), 0.7);
        close(c.eval(-1.0), 0.0);
        close(c.eval(12.0), 1.0);
    }

    #[test]
    fn quadratic_at_zero_one_and_between() {
        // control cost: margin 1, value 0
        let t = Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0).unwrap();
        close(t.eval(0.0), 1.0);
        close(t.eval(1.0), 0.0);
        close(t.eval(-1.0), 0.0);
        close(t.eval(0.5), 0.75);
        close(t.eval(-0.3), 1.0 - 0.09);
        close(t.eval(1.7), 0.0);
        // value 0.19 -> scale 0.9; at d = 1: 1 - 0.81 = 0.19
        let q = Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.19).unwrap();
        close(q.eval(1.0), 0.19);
        close(q.eval(0.5), 1.0 - 0.45 * 0.45);
    }

    #[test]
    fn zero_margin_is_an_indicator() {
        let t = Tolerance::new((0.6, 2.0), 0.0, Sigmoid::Gaussian, 0.1).unwrap();
        assert_eq!(t.eval(0.6), 1.0);
        assert_eq!(t.eval(2.0), 1.0);
        assert_eq!(t.eval(1.3), 1.0);
        assert_eq!(t.eval(0.599_999), 0.0);
        assert_eq!(t.eval(2.000_001), 0.0);
        assert_eq!(t.eval(f64::NAN), 0.0);
    }

    #[test]
    fn bad_parameters_are_errors() {
        assert!(Tolerance::new((1.0, 0.0), 1.0, Sigmoid::Gaussian, 0.1).is_err());
        assert!(Tolerance::new((0.0, 1.0), -1.0, Sigmoid::Gaussian, 0.1).is_err());
        assert!(Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Gaussian, 0.0).is_err());
        assert!(Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Gaussian, 1.0).is_err());
        assert!(Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Linear, 1.0).is_err());
        assert!(Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, -0.1).is_err());
        assert!(Tolerance::new((f64::NAN, 0.0), 1.0, Sigmoid::Linear, 0.0).is_err());
        // value_at_margin is not checked when the margin is 0, as in dm_control.
        assert!(Tolerance::new((0.0, 0.0), 0.0, Sigmoid::Gaussian, 0.0).is_ok());
        assert!(tolerance(0.0, (0.0, 0.0), 1.0, Sigmoid::Gaussian, 2.0).is_err());
        close(
            tolerance(0.0, (0.0, 0.0), 1.0, Sigmoid::Gaussian, 0.1).unwrap(),
            1.0,
        );
    }
}
