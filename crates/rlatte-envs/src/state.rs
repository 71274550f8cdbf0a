//! The physics state of a DMC task that can be read and set: positions,
//! velocities, the solver warm start and the model values the task randomises.
//!
//! No MuJoCo here: the types are plain serde data, shared by
//! [`crate::trajectory`] records and the fidelity fixtures.

/// Model values a task writes at reset (only those it randomises).
///
/// Of the seven tasks only reacher randomises a model value, the target
/// geom's position; the others serialise as `{}`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelValues {
    /// Reacher: the target geom's `(x, y)` in the world frame (`geom_pos[target][0..2]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_xy: Option<[f64; 2]>,
}

impl ModelValues {
    /// True when the task randomised no model value.
    pub fn is_empty(&self) -> bool {
        self.target_xy.is_none()
    }
}

/// Everything needed to put a task back into a state: `set_physics_state`
/// of a state read with `physics_state` continues the same trajectory.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhysicsState {
    /// Generalised positions (`mjData.qpos`, length `nq`).
    pub qpos: Vec<f64>,
    /// Generalised velocities (`mjData.qvel`, length `nv`).
    pub qvel: Vec<f64>,
    /// The constraint solver's warm start (`mjData.qacc_warmstart`, length
    /// `nv`). It changes the solver's iterations, not its answer, beyond
    /// round-off; omitted means zeros (the value right after `mj_resetData`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qacc_warmstart: Option<Vec<f64>>,
    /// Model values the task randomised.
    #[serde(default)]
    pub model: ModelValues,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_round_trip_and_unknown_fields() {
        let s = PhysicsState {
            qpos: vec![0.1, -2.5],
            qvel: vec![1e-17, 3.0],
            qacc_warmstart: None,
            model: ModelValues {
                target_xy: Some([0.05, -0.125]),
            },
        };
        let json = serde_json::to_string(&s).unwrap();
        assert!(!json.contains("qacc_warmstart"), "{json}");
        let back: PhysicsState = serde_json::from_str(&json).unwrap();
        assert_eq!(back, s);
        let empty = serde_json::to_string(&ModelValues::default()).unwrap();
        assert_eq!(empty, "{}");
        assert!(serde_json::from_str::<ModelValues>("{\"mass\":[1.0]}").is_err());
        // Floats read back bit for bit (serde_json's float_roundtrip).
        let hard = PhysicsState {
            qpos: vec![
                -0.18307911153779577,
                10.370718414799361,
                0.1 + 0.2,
                1.0 / 3.0,
            ],
            qvel: vec![121.93075880197661, -5e-324, 1.7976931348623157e308],
            qacc_warmstart: Some(vec![f64::MIN_POSITIVE, -680.4638265513323]),
            model: ModelValues::default(),
        };
        let back: PhysicsState =
            serde_json::from_str(&serde_json::to_string(&hard).unwrap()).unwrap();
        for (a, b) in back
            .qpos
            .iter()
            .chain(&back.qvel)
            .zip(hard.qpos.iter().chain(&hard.qvel))
        {
            assert_eq!(a.to_bits(), b.to_bits());
        }
        assert_eq!(back, hard);
        let minimal: PhysicsState = serde_json::from_str("{\"qpos\":[1],\"qvel\":[2]}").unwrap();
        assert!(minimal.model.is_empty());
    }
}
