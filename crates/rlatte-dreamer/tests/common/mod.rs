//! A small deterministic pixel environment and a tiny Dreamer configuration
//! for the integration tests: a point on a line, pushed by a 1-D action,
//! rendered as a bright column on a 64×64 frame; reward for staying near the
//! centre.

#![allow(dead_code)]

use rlatte_dreamer::{DreamerConfig, DreamerTrainConfig, Episode, EpisodeReplay};
use rlatte_envs::{Env, EnvError, EnvSpec, Observation, PixelShape, TimeStep};

/// The point environment.
pub struct PointEnv {
    spec: EnvSpec,
    x: f64,
    t: usize,
    render: bool,
}

impl PointEnv {
    /// Episodes of `len` agent steps.
    pub fn new(len: usize) -> Self {
        Self {
            spec: EnvSpec {
                name: "point".into(),
                action_low: vec![-1.0],
                action_high: vec![1.0],
                state_dim: 1,
                pixels: Some(PixelShape {
                    channels: 3,
                    height: 64,
                    width: 64,
                }),
                max_episode_steps: len,
                control_timestep: 0.02,
            },
            x: 0.0,
            t: 0,
            render: true,
        }
    }

    fn obs(&self) -> Observation {
        Observation {
            state: vec![self.x as f32],
            pixels: self.render.then(|| frame(self.x)),
        }
    }
}

/// The frame of position `x` in [−1, 1]: a 6-pixel-wide column.
pub fn frame(x: f64) -> Vec<u8> {
    let c = ((x + 1.0) * 0.5 * 57.0).round() as usize;
    let mut f = vec![20u8; 3 * 64 * 64];
    for ch in 0..3 {
        for row in 0..64 {
            for col in c..c + 6 {
                f[(ch * 64 + row) * 64 + col] = 200 + 20 * ch as u8;
            }
        }
    }
    f
}

impl Env for PointEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.x = ((seed % 1000) as f64 / 1000.0) * 1.6 - 0.8;
        self.t = 0;
        Ok(TimeStep {
            observation: self.obs(),
            reward: 0.0,
            terminated: false,
            truncated: false,
        })
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let a = action[0].clamp(-1.0, 1.0) as f64;
        self.x = (self.x + 0.2 * a).clamp(-1.0, 1.0);
        self.t += 1;
        Ok(TimeStep {
            observation: self.obs(),
            reward: 1.0 - self.x.abs(),
            terminated: false,
            truncated: self.t >= self.spec.max_episode_steps,
        })
    }

    fn set_render(&mut self, on: bool) {
        self.render = on;
    }
}

/// Dreamer with small networks (64×64 frames still).
pub fn tiny_config() -> DreamerConfig {
    DreamerConfig {
        cnn_depth: 4,
        deter_size: 16,
        stoch_size: 4,
        hidden_size: 16,
        units: 16,
        horizon: 5,
        actor_mode_samples: 10,
        ..DreamerConfig::default()
    }
}

/// A short schedule: prefill 2 episodes of 10 steps, train every 10.
pub fn tiny_train() -> DreamerTrainConfig {
    DreamerTrainConfig {
        env_steps: 120,
        action_repeat: 1,
        prefill_env_steps: 20,
        train_every_env_steps: 10,
        train_steps: 2,
        batch_size: 3,
        batch_length: 6,
        eval_every_env_steps: 40,
        eval_episodes: 1,
        checkpoint_every_env_steps: 40,
        checkpoint_replay: true,
        seed: 7,
    }
}

/// A replay of `episodes` random-walk episodes of `len` steps on [`PointEnv`].
pub fn point_replay(episodes: usize, len: usize) -> EpisodeReplay {
    let mut r = EpisodeReplay::new(3 * 64 * 64, 1).unwrap();
    for e in 0..episodes {
        let mut x = -0.8 + 1.6 * e as f64 / episodes.max(1) as f64;
        let mut ep = Episode {
            frames: frame(x),
            actions: vec![0.0],
            rewards: vec![0.0],
        };
        for t in 0..len {
            let a = ((t * 7 + e * 3) % 5) as f64 / 2.0 - 1.0;
            x = (x + 0.2 * a).clamp(-1.0, 1.0);
            ep.frames.extend(frame(x));
            ep.actions.push(a as f32);
            ep.rewards.push((1.0 - x.abs()) as f32);
        }
        r.add(ep).unwrap();
    }
    r
}
