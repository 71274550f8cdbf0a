//! The seven DeepMind Control Suite tasks over MuJoCo: [`DmcEnv`], built from
//! a [`DmcConfig`], implementing [`Env`] exactly as dm_control 1.0.50's
//! `control.Environment` runs them.
//!
//! * `reset(seed)`: `mj_resetData`, the task's initial-state randomisation
//!   from a ChaCha8 stream seeded with `seed` (same seed, same state; not
//!   numpy's numbers), then `mj_forward` with actuation disabled.
//! * `step(action)`: the action is checked (wrong length, NaN or infinity is
//!   an error), clipped to the actuator control range [−1, 1] and written to
//!   `ctrl`; then `n_sub_steps` physics steps with dm_control's legacy
//!   stepping (see [`physics`]), then the reward and the state observation
//!   from the up-to-date kinematics. After 1000 control steps the episode is
//!   truncated (`truncated = true`, `terminated` is always false); stepping
//!   again needs a reset.
//! * Pixels: with a render config, camera 0 is drawn once per control step
//!   (never per physics step) into `Observation.pixels`, channels-first u8,
//!   unless [`Env::set_render`] turned it off.
//!
//! One file per task holds its constants, reward and observation layout.

pub mod physics;
pub mod randomizers;

mod ball_in_cup;
mod cartpole;
mod cheetah;
mod finger;
mod hopper;
mod reacher;
mod walker;

use std::path::PathBuf;

use crate::env::{Env, EnvSpec, Observation, TimeStep};
use crate::error::EnvError;
use crate::render::{RenderConfig, Renderer};
use crate::state::{ModelValues, PhysicsState};
use crate::task::Task;

pub use physics::{MjDataOwned, Physics, MODELS_ENV};
pub use randomizers::{Draw, Sampler};

/// What one task does on top of the physics.
pub(crate) trait TaskLogic: std::fmt::Debug + Send {
    /// Randomise the initial state (after `mj_resetData`, before the final forward).
    fn initialize_episode(&mut self, p: &mut Physics, rng: &mut Sampler) -> Result<(), EnvError>;
    /// Reward of the current state (and the controls in `ctrl`).
    fn reward(&self, p: &Physics) -> f64;
    /// Append the flattened state observation to `out`.
    fn observation(&self, p: &Physics, out: &mut Vec<f64>);
    /// The model values the task randomised.
    fn model_values(&self, _p: &Physics) -> ModelValues {
        ModelValues::default()
    }
    /// Write randomised model values back (before a forward pass).
    fn set_model_values(&mut self, _p: &mut Physics, v: &ModelValues) -> Result<(), EnvError> {
        if v.is_empty() {
            Ok(())
        } else {
            Err(EnvError::InvalidState(format!(
                "this task randomises no model value, got {v:?}"
            )))
        }
    }
}

/// How to build a [`DmcEnv`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DmcConfig {
    /// Which task.
    pub task: Task,
    /// Folder holding `<domain>.xml` and `common/`; `None` reads
    /// `$RLATTE_DMC_MODELS` (cargo sets it to the folder `cargo xtask setup` fills).
    #[serde(default)]
    pub models_dir: Option<PathBuf>,
    /// Render pixels with this config; `None` gives state observations only.
    #[serde(default)]
    pub render: Option<RenderConfig>,
}

impl Default for DmcConfig {
    fn default() -> Self {
        Self {
            task: Task::CartpoleSwingup,
            models_dir: None,
            render: None,
        }
    }
}

impl DmcConfig {
    /// State-only config for `task`, models from the environment.
    pub fn state(task: Task) -> Self {
        Self {
            task,
            ..Self::default()
        }
    }
}

/// Where the episode stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// No reset yet.
    Fresh,
    /// Inside an episode.
    Running,
    /// Truncated or failed: reset first.
    Over,
}

/// A DMC task as an [`Env`].
pub struct DmcEnv {
    task: Task,
    physics: Physics,
    logic: Box<dyn TaskLogic>,
    spec: EnvSpec,
    n_sub_steps: usize,
    steps: usize,
    phase: Phase,
    obs: Vec<f64>,
    renderer: Option<Renderer>,
    render_on: bool,
    frame: Vec<u8>,
}

impl std::fmt::Debug for DmcEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DmcEnv")
            .field("task", &self.task)
            .field("steps", &self.steps)
            .field("phase", &self.phase)
            .field("renderer", &self.renderer)
            .finish()
    }
}

impl DmcEnv {
    /// Load the task's model and, with a render config, open a renderer.
    pub fn new(cfg: &DmcConfig) -> Result<Self, EnvError> {
        let dir = physics::resolve_models_dir(cfg.models_dir.as_deref())?;
        let task = cfg.task;
        let mut physics = Physics::load(task, &dir)?;
        let logic: Box<dyn TaskLogic> = match task {
            Task::CartpoleSwingup => Box::new(cartpole::CartpoleSwingup::new(&mut physics)?),
            Task::WalkerWalk => Box::new(walker::WalkerWalk::new(&mut physics)?),
            Task::CheetahRun => Box::new(cheetah::CheetahRun::new(&mut physics)?),
            Task::FingerSpin => Box::new(finger::FingerSpin::new(&mut physics)?),
            Task::ReacherEasy => Box::new(reacher::ReacherEasy::new(&mut physics)?),
            Task::BallInCupCatch => Box::new(ball_in_cup::BallInCupCatch::new(&mut physics)?),
            Task::HopperStand => Box::new(hopper::HopperStand::new(&mut physics)?),
        };
        physics.reset();
        let mut obs = Vec::new();
        logic.observation(&physics, &mut obs);
        let renderer = match &cfg.render {
            Some(rc) => Some(Renderer::new(physics.model(), rc)?),
            None => None,
        };
        let m = physics.model();
        let ranges = m.actuator_ctrlrange();
        let n_sub_steps = task.n_sub_steps();
        let spec = EnvSpec {
            name: task.name().to_string(),
            action_low: ranges.iter().map(|r| r[0] as f32).collect(),
            action_high: ranges.iter().map(|r| r[1] as f32).collect(),
            state_dim: obs.len(),
            pixels: renderer.as_ref().map(Renderer::shape),
            max_episode_steps: task.episode_steps(),
            control_timestep: physics.timestep() * n_sub_steps as f64,
        };
        Ok(Self {
            task,
            physics,
            logic,
            spec,
            n_sub_steps,
            steps: 0,
            phase: Phase::Fresh,
            obs,
            renderer,
            render_on: true,
            frame: Vec::new(),
        })
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }

    /// Physics steps per control step.
    pub fn n_sub_steps(&self) -> usize {
        self.n_sub_steps
    }

    /// Control steps taken in the current episode.
    pub fn steps_taken(&self) -> usize {
        self.steps
    }

    /// The physics (model and data), e.g. for benches and inspection.
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// Mutable physics. Writing to it bypasses the task: the next
    /// observation and reward describe whatever state it leaves.
    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }

    /// The renderer, when the config asked for pixels.
    pub fn renderer(&self) -> Option<&Renderer> {
        self.renderer.as_ref()
    }

    /// The current physics state: qpos, qvel, the solver warm start and the
    /// model values the task randomised.
    pub fn physics_state(&self) -> PhysicsState {
        let d = self.physics.data();
        PhysicsState {
            qpos: d.qpos().to_vec(),
            qvel: d.qvel().to_vec(),
            qacc_warmstart: Some(d.qacc_warmstart().to_vec()),
            model: self.logic.model_values(&self.physics),
        }
    }

    /// Put the simulation into `state` (then `mj_forward` with actuation
    /// disabled, as after a reset) and return the observation there. The step
    /// counter is kept inside a running episode; otherwise an episode starts
    /// at step 0. Wrong lengths, non-finite values or model values the task
    /// does not randomise are errors, and leave the state unchanged.
    pub fn set_physics_state(&mut self, state: &PhysicsState) -> Result<Observation, EnvError> {
        let (nq, nv) = {
            let d = self.physics.data();
            (d.qpos().len(), d.qvel().len())
        };
        check_vec("qpos", &state.qpos, nq)?;
        check_vec("qvel", &state.qvel, nv)?;
        if let Some(w) = &state.qacc_warmstart {
            check_vec("qacc_warmstart", w, nv)?;
        }
        if let Some(xy) = state.model.target_xy {
            if !xy.iter().all(|v| v.is_finite()) {
                return Err(EnvError::InvalidState(format!(
                    "model.target_xy {xy:?} is not finite"
                )));
            }
        }
        self.logic
            .set_model_values(&mut self.physics, &state.model)?;
        let d = self.physics.data_mut();
        d.qpos_mut().copy_from_slice(&state.qpos);
        d.qvel_mut().copy_from_slice(&state.qvel);
        match &state.qacc_warmstart {
            Some(w) => d.qacc_warmstart_mut().copy_from_slice(w),
            None => d.qacc_warmstart_mut().fill(0.0),
        }
        if let Err(e) = self.physics.forward() {
            self.phase = Phase::Over;
            return Err(e);
        }
        if self.phase != Phase::Running {
            self.steps = 0;
            self.phase = Phase::Running;
        }
        self.observe()
    }

    /// The state observation of the current state, in f64 (the `Env`
    /// observation is this, cast to f32).
    pub fn state_observation(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.spec.state_dim);
        self.logic.observation(&self.physics, &mut out);
        out
    }

    /// The task's reward for the current state and controls.
    pub fn current_reward(&self) -> f64 {
        self.logic.reward(&self.physics)
    }

    /// Reset drawing the given random numbers instead of the seeded stream:
    /// for fidelity tests that replay the draws numpy made inside dm_control.
    /// An error when the task asks for another kind of draw, other bounds,
    /// or a different number of draws than recorded.
    pub fn reset_with_draws(&mut self, draws: Vec<Draw>) -> Result<TimeStep, EnvError> {
        self.reset_from(Sampler::replay(draws))
    }

    fn reset_from(&mut self, mut rng: Sampler) -> Result<TimeStep, EnvError> {
        self.phase = Phase::Over;
        self.physics.reset();
        let init = self.logic.initialize_episode(&mut self.physics, &mut rng);
        rng.finish()?;
        init?;
        self.physics.forward()?;
        self.steps = 0;
        self.phase = Phase::Running;
        Ok(TimeStep {
            observation: self.observe()?,
            reward: 0.0,
            terminated: false,
            truncated: false,
        })
    }

    fn observe(&mut self) -> Result<Observation, EnvError> {
        self.obs.clear();
        self.logic.observation(&self.physics, &mut self.obs);
        let state = self.obs.iter().map(|&v| v as f32).collect();
        let pixels = match (&mut self.renderer, self.render_on) {
            (Some(r), true) => {
                r.render(self.physics.data_mut(), &mut self.frame)?;
                Some(self.frame.clone())
            }
            _ => None,
        };
        Ok(Observation { state, pixels })
    }

    fn write_action(&mut self, action: &[f32]) -> Result<(), EnvError> {
        let expected = self.spec.action_dim();
        if action.len() != expected {
            return Err(EnvError::ActionLength {
                expected,
                got: action.len(),
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction { index, value });
        }
        let (low, high) = (&self.spec.action_low, &self.spec.action_high);
        let ctrl = self.physics.data_mut().ctrl_mut();
        for (i, (c, &a)) in ctrl.iter_mut().zip(action).enumerate() {
            *c = f64::from(a.clamp(low[i], high[i]));
        }
        Ok(())
    }
}

fn check_vec(name: &str, v: &[f64], len: usize) -> Result<(), EnvError> {
    if v.len() != len {
        return Err(EnvError::InvalidState(format!(
            "{name} has {} values, the model has {len}",
            v.len()
        )));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(EnvError::InvalidState(format!(
            "{name}[{i}] is {}, not finite",
            v[i]
        )));
    }
    Ok(())
}

impl Env for DmcEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.reset_from(Sampler::seeded(seed))
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        match self.phase {
            Phase::Fresh => return Err(EnvError::NeedsReset("before the first reset")),
            Phase::Over => return Err(EnvError::NeedsReset("after the episode ended")),
            Phase::Running => {}
        }
        self.write_action(action)?;
        if let Err(e) = self.physics.step(self.n_sub_steps) {
            self.phase = Phase::Over;
            return Err(e);
        }
        self.steps += 1;
        let reward = self.logic.reward(&self.physics);
        let truncated = self.steps >= self.spec.max_episode_steps;
        if truncated {
            self.phase = Phase::Over;
        }
        Ok(TimeStep {
            observation: self.observe()?,
            reward,
            terminated: false,
            truncated,
        })
    }

    fn set_render(&mut self, on: bool) {
        self.render_on = on;
    }
}
