//! Control steps per second of each DMC task against its raw physics.
//!
//! `cargo run --release -p rlatte-envs --example step_rate [seconds] [rounds]`
//!
//! For each task: `env.step` (checks, clip, dm_control's legacy stepping,
//! reward, observation; no pixels) against the raw physics of one control
//! step (`n_sub_steps` plain `mj_step` calls with the same controls, from
//! the same initial states) and against dm_control's stepping alone
//! (`Physics::step`, with the trailing `mj_step1`), alternating `rounds` times and keeping each
//! side's best rate (the machine may be shared). A measurement, printed,
//! never asserted.

use std::time::{Duration, Instant};

use rlatte_envs::{DmcConfig, DmcEnv, Env, EnvError, Task};

fn actions(dim: usize) -> Vec<Vec<f32>> {
    (0..97)
        .map(|t| {
            (0..dim)
                .map(|i| (((t * 31 + i * 17) % 41) as f32 / 20.0) - 1.0)
                .collect()
        })
        .collect()
}

/// Control steps per second of `env.step`, episodes reset with seeds 0, 1, ...
fn env_rate(env: &mut DmcEnv, acts: &[Vec<f32>], budget: Duration) -> Result<f64, EnvError> {
    let (mut n, mut episode, start) = (0usize, 0u64, Instant::now());
    env.reset(episode)?;
    while start.elapsed() < budget {
        for a in acts {
            if env.step(a)?.is_last() {
                episode += 1;
                env.reset(episode)?;
            }
            n += 1;
        }
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

/// Control steps per second of the raw physics (`legacy`: dm_control's
/// stepping, with its trailing `mj_step1`), same resets and controls.
fn raw_rate(
    env: &mut DmcEnv,
    acts: &[Vec<f32>],
    budget: Duration,
    legacy: bool,
) -> Result<f64, EnvError> {
    let n_sub = env.n_sub_steps();
    let (mut n, mut episode, start) = (0usize, 0u64, Instant::now());
    env.reset(episode)?;
    let mut in_episode = 0;
    while start.elapsed() < budget {
        for a in acts {
            let p = env.physics_mut();
            for (c, &v) in p.data_mut().ctrl_mut().iter_mut().zip(a) {
                *c = f64::from(v.clamp(-1.0, 1.0));
            }
            if legacy {
                p.step(n_sub)?;
            } else {
                p.raw_steps(n_sub);
            }
            n += 1;
            in_episode += 1;
            if in_episode == 1000 {
                in_episode = 0;
                episode += 1;
                env.reset(episode)?;
            }
        }
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // SAFETY: called first, before anything else uses MuJoCo (single thread).
    unsafe { rlatte_envs::dmc::physics::mujoco_log_console_only() };
    let mut args = std::env::args().skip(1);
    let secs: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1.0);
    let rounds: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3);
    let budget = Duration::from_secs_f64(secs);
    println!(
        "{:<18} {:>5} {:>11} {:>11} {:>11} {:>9} {:>9}",
        "task", "n_sub", "env.step/s", "raw/s", "legacy/s", "raw/step", "leg/step"
    );
    for task in Task::ALL {
        let mut env = DmcEnv::new(&DmcConfig::state(task))?;
        let acts = actions(env.spec().action_dim());
        let (mut best_env, mut best_raw, mut best_leg) = (0f64, 0f64, 0f64);
        for _ in 0..rounds {
            best_env = best_env.max(env_rate(&mut env, &acts, budget)?);
            best_raw = best_raw.max(raw_rate(&mut env, &acts, budget, false)?);
            best_leg = best_leg.max(raw_rate(&mut env, &acts, budget, true)?);
        }
        println!(
            "{:<18} {:>5} {:>11.0} {:>11.0} {:>11.0} {:>9.3} {:>9.3}",
            task.name(),
            env.n_sub_steps(),
            best_env,
            best_raw,
            best_leg,
            best_raw / best_env,
            best_leg / best_env
        );
    }
    Ok(())
}
