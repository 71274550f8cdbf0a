//! The seven DeepMind Control Suite tasks of the paper, by name.
//!
//! [`Task`] needs no MuJoCo: configs and the CLI name tasks with it. Names are
//! snake case (`cartpole_swingup`); `FromStr` also accepts kebab case
//! (`cartpole-swingup`), any letter case, and dm_control's `domain/task`
//! spelling, and its error lists the known tasks.

use std::fmt;
use std::str::FromStr;

use crate::error::EnvError;

/// One of the seven DMC tasks, with dm_control 1.0.50's episode constants.
///
/// Each variant's doc gives its state observation: dm_control's
/// `get_observation` dict flattened in key order (the task files in
/// `dmc/` give the reward and reset details).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// `cartpole.swingup`: 1 RK4 step of 0.01 s per control step; 1 action.
    /// State (5): `position` = [cart x, pole xmat.zz, pole xmat.xz], `velocity` = qvel (2).
    #[serde(alias = "cartpole-swingup")]
    CartpoleSwingup,
    /// `walker.walk`: 10 steps of 0.0025 s; 6 actions.
    /// State (24): `orientations` = [xmat.xx, xmat.xz] of the 7 bodies (14),
    /// `height` = torso z (1), `velocity` = qvel (9).
    #[serde(alias = "walker-walk")]
    WalkerWalk,
    /// `cheetah.run`: 1 step of 0.01 s; 6 actions.
    /// State (17): `position` = qpos without root x (8), `velocity` = qvel (9).
    #[serde(alias = "cheetah-run")]
    CheetahRun,
    /// `finger.spin`: 2 steps of 0.01 s; 2 actions.
    /// State (9): `position` = [proximal, distal, tip x − spinner x, tip z − spinner z],
    /// `velocity` = [proximal, distal, hinge] joint velocities (3),
    /// `touch` = log1p([touchtop, touchbottom]) (2).
    #[serde(alias = "finger-spin")]
    FingerSpin,
    /// `reacher.easy`: 1 step of 0.02 s; 2 actions.
    /// State (6): `position` = qpos (2), `to_target` = target xy − finger xy (2),
    /// `velocity` = qvel (2).
    #[serde(alias = "reacher-easy")]
    ReacherEasy,
    /// `ball_in_cup.catch`: 10 steps of 0.002 s; 2 actions.
    /// State (8): `position` = qpos [cup x, cup z, ball x, ball z], `velocity` = qvel (4).
    #[serde(alias = "ball-in-cup-catch")]
    BallInCupCatch,
    /// `hopper.stand`: 4 steps of 0.005 s; 4 actions.
    /// State (15): `position` = qpos without root x (6), `velocity` = qvel (7),
    /// `touch` = log1p([touch_toe, touch_heel]) (2).
    #[serde(alias = "hopper-stand")]
    HopperStand,
}

impl Task {
    /// All tasks, in the paper's order.
    pub const ALL: [Task; 7] = [
        Task::CartpoleSwingup,
        Task::WalkerWalk,
        Task::CheetahRun,
        Task::FingerSpin,
        Task::ReacherEasy,
        Task::BallInCupCatch,
        Task::HopperStand,
    ];

    /// Snake-case name, e.g. `cartpole_swingup`.
    pub fn name(self) -> &'static str {
        match self {
            Task::CartpoleSwingup => "cartpole_swingup",
            Task::WalkerWalk => "walker_walk",
            Task::CheetahRun => "cheetah_run",
            Task::FingerSpin => "finger_spin",
            Task::ReacherEasy => "reacher_easy",
            Task::BallInCupCatch => "ball_in_cup_catch",
            Task::HopperStand => "hopper_stand",
        }
    }

    /// dm_control domain; the model file is `<domain>.xml`.
    pub fn domain(self) -> &'static str {
        match self {
            Task::CartpoleSwingup => "cartpole",
            Task::WalkerWalk => "walker",
            Task::CheetahRun => "cheetah",
            Task::FingerSpin => "finger",
            Task::ReacherEasy => "reacher",
            Task::BallInCupCatch => "ball_in_cup",
            Task::HopperStand => "hopper",
        }
    }

    /// Physics steps per control step (`control_timestep / timestep`).
    pub fn n_sub_steps(self) -> usize {
        match self {
            Task::CartpoleSwingup | Task::CheetahRun | Task::ReacherEasy => 1,
            Task::FingerSpin => 2,
            Task::HopperStand => 4,
            Task::WalkerWalk | Task::BallInCupCatch => 10,
        }
    }

    /// Control steps per episode (`time_limit / control_timestep`): 1000 for all seven.
    pub fn episode_steps(self) -> usize {
        1000
    }

    /// Comma-separated list of the known names (for error messages).
    pub fn known_names() -> String {
        Task::ALL
            .iter()
            .map(|t| t.name())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = EnvError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let norm: String = s
            .trim()
            .chars()
            .map(|c| match c {
                '-' | '/' | '.' => '_',
                c => c.to_ascii_lowercase(),
            })
            .collect();
        Task::ALL
            .iter()
            .copied()
            .find(|t| t.name() == norm)
            .ok_or_else(|| EnvError::UnknownTask {
                name: s.to_string(),
                known: Task::known_names(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for t in Task::ALL {
            assert_eq!(t.name().parse::<Task>().unwrap(), t);
            assert_eq!(t.name().replace('_', "-").parse::<Task>().unwrap(), t);
            let json = serde_json::to_string(&t).unwrap();
            assert_eq!(json, format!("\"{}\"", t.name()));
            assert_eq!(serde_json::from_str::<Task>(&json).unwrap(), t);
            let kebab = format!("\"{}\"", t.name().replace('_', "-"));
            assert_eq!(serde_json::from_str::<Task>(&kebab).unwrap(), t);
        }
        assert_eq!("Walker/Walk".parse::<Task>().unwrap(), Task::WalkerWalk);
        assert_eq!(
            "ball_in_cup.catch".parse::<Task>().unwrap(),
            Task::BallInCupCatch
        );
    }

    #[test]
    fn unknown_task_lists_known_ones() {
        let err = "humanoid_run".parse::<Task>().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("humanoid_run"), "{msg}");
        for t in Task::ALL {
            assert!(msg.contains(t.name()), "{msg} lacks {t}");
        }
        assert!(serde_json::from_str::<Task>("\"humanoid_run\"").is_err());
    }
}
