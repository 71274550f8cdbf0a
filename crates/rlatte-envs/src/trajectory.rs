//! Trajectory records for `cargo xtask rollout`: JSON lines, the first the
//! physics state after reset ([`TrajectoryHeader`]), then one
//! [`TrajectoryStep`] per control step; and [`rollout`], which runs one
//! (feature `mujoco`).
//!
//! ```text
//! {"task":"walker_walk","seed":3,"qpos":[..],"qvel":[..],"model":{}}
//! {"t":0,"action":[..],"reward":0.12,"qpos":[..],"qvel":[..],"truncated":false}
//! ```
//!
//! Floats are written with the shortest representation that parses back to
//! the same f64 (serde_json), so a record replays bit for bit.

use std::io::BufRead;

use crate::error::EnvError;
use crate::state::ModelValues;
use crate::task::Task;

/// First line: the state right after `reset(seed)`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryHeader {
    /// The task.
    pub task: Task,
    /// The reset seed.
    pub seed: u64,
    /// qpos after reset.
    pub qpos: Vec<f64>,
    /// qvel after reset.
    pub qvel: Vec<f64>,
    /// Every model value the task randomised (e.g. reacher's `target_xy`).
    pub model: ModelValues,
}

/// One line per control step.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryStep {
    /// Index of the control step, from 0.
    pub t: usize,
    /// The action applied (as given, before clipping).
    pub action: Vec<f32>,
    /// The step's reward.
    pub reward: f64,
    /// qpos after the step.
    pub qpos: Vec<f64>,
    /// qvel after the step.
    pub qvel: Vec<f64>,
    /// The episode was cut by the time limit at this step.
    pub truncated: bool,
}

/// Where the actions of a rollout come from.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionSource {
    /// Uniform in the spec's bounds, drawn from a ChaCha8 stream seeded with
    /// the rollout's seed (a different stream from the reset's).
    Uniform,
    /// These actions, one per step.
    List(Vec<Vec<f32>>),
}

/// What a rollout did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutSummary {
    /// Control steps taken.
    pub steps: usize,
    /// Sum of the rewards.
    pub total_reward: f64,
    /// The last step was truncated by the time limit.
    pub truncated: bool,
}

/// Read up to `max` actions, one JSON array of finite numbers per line
/// (blank lines skipped; lines after the `max`-th action are not read, so
/// memory follows what a rollout of `max` steps needs). Errors name the line.
pub fn read_actions(reader: impl BufRead, max: usize) -> Result<Vec<Vec<f32>>, EnvError> {
    let mut out = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        if out.len() == max {
            break;
        }
        let bad =
            |what: String| EnvError::InvalidArgument(format!("actions line {}: {what}", i + 1));
        let line = line.map_err(|e| bad(format!("cannot read it: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        let a: Vec<f32> = serde_json::from_str(&line)
            .map_err(|e| bad(format!("expected a JSON array of numbers: {e}")))?;
        if a.is_empty() {
            return Err(bad("an empty action".into()));
        }
        if let Some(x) = a.iter().find(|x| !x.is_finite()) {
            return Err(bad(format!("{x} is not a finite f32")));
        }
        out.push(a);
    }
    Ok(out)
}

#[cfg(feature = "mujoco")]
pub use run::{rollout, FrameSink};

#[cfg(feature = "mujoco")]
mod run {
    use std::io::Write;

    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::{ActionSource, RolloutSummary, TrajectoryHeader, TrajectoryStep};
    use crate::dmc::DmcEnv;
    use crate::env::{Env, PixelShape};
    use crate::error::EnvError;

    /// Receives the rendered frame of each step: `(t, chw_pixels, shape)`.
    pub type FrameSink<'a> = &'a mut dyn FnMut(usize, &[u8], PixelShape) -> Result<(), EnvError>;

    fn to_json_line<T: serde::Serialize>(out: &mut impl Write, v: &T) -> Result<(), EnvError> {
        serde_json::to_writer(&mut *out, v)
            .map_err(|e| EnvError::Other(format!("writing a trajectory line: {e}")))?;
        out.write_all(b"\n")?;
        Ok(())
    }

    /// Reset `env` with `seed`, then take up to `steps` control steps with
    /// actions from `actions` (action repeat 1), writing the JSON lines to
    /// `out`. Stops early when the episode is truncated. A `List` shorter than
    /// `steps` or with a wrongly sized action is an error before anything is
    /// written. With `frames`, each step's pixels go to it (the env must render).
    pub fn rollout(
        env: &mut DmcEnv,
        seed: u64,
        steps: usize,
        actions: &ActionSource,
        mut out: impl Write,
        frames: Option<FrameSink<'_>>,
    ) -> Result<RolloutSummary, EnvError> {
        let spec = env.spec().clone();
        if let ActionSource::List(list) = actions {
            let needed = steps.min(spec.max_episode_steps);
            if list.len() < needed {
                return Err(EnvError::InvalidArgument(format!(
                    "{} actions given for {needed} steps",
                    list.len()
                )));
            }
            if let Some((i, a)) = list
                .iter()
                .enumerate()
                .find(|(_, a)| a.len() != spec.action_dim())
            {
                return Err(EnvError::InvalidArgument(format!(
                    "action {i} has {} values, {} expects {}",
                    a.len(),
                    spec.name,
                    spec.action_dim()
                )));
            }
        }
        if frames.is_some() && spec.pixels.is_none() {
            return Err(EnvError::InvalidArgument(
                "frames asked for, but the environment does not render (give it a render config)"
                    .into(),
            ));
        }
        let mut frames = frames;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1);

        env.reset(seed)?;
        let st = env.physics_state();
        to_json_line(
            &mut out,
            &TrajectoryHeader {
                task: env.task(),
                seed,
                qpos: st.qpos,
                qvel: st.qvel,
                model: st.model,
            },
        )?;
        let mut summary = RolloutSummary {
            steps: 0,
            total_reward: 0.0,
            truncated: false,
        };
        let mut action = vec![0f32; spec.action_dim()];
        for t in 0..steps {
            match actions {
                ActionSource::Uniform => {
                    for (i, a) in action.iter_mut().enumerate() {
                        let (lo, hi) = (spec.action_low[i], spec.action_high[i]);
                        *a = lo + (hi - lo) * rng.gen::<f32>();
                    }
                }
                ActionSource::List(list) => action.copy_from_slice(&list[t]),
            }
            let ts = env.step(&action)?;
            if let (Some(sink), Some(px), Some(shape)) = (
                frames.as_mut(),
                ts.observation.pixels.as_deref(),
                spec.pixels,
            ) {
                sink(t, px, shape)?;
            }
            let d = env.physics().data();
            to_json_line(
                &mut out,
                &TrajectoryStep {
                    t,
                    action: action.clone(),
                    reward: ts.reward,
                    qpos: d.qpos().to_vec(),
                    qvel: d.qvel().to_vec(),
                    truncated: ts.truncated,
                },
            )?;
            summary.steps += 1;
            summary.total_reward += ts.reward;
            summary.truncated = ts.truncated;
            if ts.is_last() {
                break;
            }
        }
        out.flush()?;
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn read_actions_parses_lines_and_reports_bad_ones() {
        let text = "[0.5, -1]\n\n[1e-3,2]\n";
        let a = read_actions(text.as_bytes(), 10).unwrap();
        assert_eq!(a, vec![vec![0.5, -1.0], vec![1e-3, 2.0]]);
        assert_eq!(read_actions(text.as_bytes(), 1).unwrap().len(), 1);
        let err = read_actions("[0.5]\n{\"a\":1}\n".as_bytes(), 10).unwrap_err();
        assert!(err.to_string().contains("line 2"), "{err}");
        for bad in ["[1e39]", "[]", "[0.5, \"x\"]"] {
            let err = read_actions(format!("[0]\n{bad}\n").as_bytes(), 10).unwrap_err();
            assert!(err.to_string().contains("actions line 2: "), "{bad}: {err}");
        }
    }

    /// Every truncation and 1024 random 1-3 byte corruptions of an actions
    /// file, as bytes (so also invalid UTF-8): actions, or an error naming
    /// the line, never a panic; at most `max` actions are kept.
    #[test]
    fn truncated_and_corrupted_actions_are_errors_not_panics() {
        use proptest::prelude::*;
        let text: String = (0..40)
            .map(|i| format!("[{}, -0.25, 1e-3]\n", i as f32 / 40.0))
            .collect();
        let good = text.as_bytes();
        let read = |b: &[u8]| -> Result<(), TestCaseError> {
            match read_actions(b, 32) {
                Ok(a) => {
                    prop_assert!(a.len() <= 32);
                    prop_assert!(a.iter().flatten().all(|x| x.is_finite()));
                }
                Err(e) => prop_assert!(e.to_string().contains("actions line "), "{}", e),
            }
            Ok(())
        };
        for cut in 0..good.len() {
            read(&good[..cut]).unwrap();
        }
        let tried = rlatte_testkit::corrupted_copies(good, 1024, read);
        println!(
            "actions JSONL: {} truncations, {tried} corrupted copies",
            good.len()
        );
        assert!(good.len() > 500);
        assert_eq!(tried, 1024);
    }

    #[test]
    fn step_line_round_trips() {
        let s = TrajectoryStep {
            t: 3,
            action: vec![0.25, -1.0],
            reward: 0.1 + 0.2,
            qpos: vec![1.0 / 3.0],
            qvel: vec![-2.5e-300],
            truncated: false,
        };
        let line = serde_json::to_string(&s).unwrap();
        assert!(line.starts_with("{\"t\":3,\"action\""), "{line}");
        assert_eq!(serde_json::from_str::<TrajectoryStep>(&line).unwrap(), s);
    }
}
