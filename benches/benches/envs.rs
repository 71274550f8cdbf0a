//! Environment benches: one iteration is one control step or one frame.
//!
//! - `envs/<task>_physics`: the raw `mj_step` calls of one control step (ctrl written, no task
//!   logic): the floor a control step is compared to.
//! - `envs/<task>_physics_dmc`: the same steps the dm_control way (`mj_step2`, `mj_step`s, then a
//!   trailing `mj_step1` so the reward sees up-to-date kinematics): the physics share of a step.
//! - `envs/<task>_step`: a full `DmcEnv::step` (action checks, dm_control-style stepping, reward,
//!   state observation), state only.
//! - `envs/<task>_render_{84,100}/<backend>_<mode>`: one `Renderer::render` of camera 0.
//!
//! Both step benches replay the same 1000 seeded uniform actions and reset every 1000 steps (the
//! reset is inside the timing, 1/1000 of it). One process renders with one backend: the backend
//! is `MUJOCO_GL` (unset: EGL, else OSMesa), so run the suite once per backend:
//!
//! ```text
//! MUJOCO_GL=egl    cargo bench -p rlatte-benches --bench envs
//! MUJOCO_GL=osmesa cargo bench -p rlatte-benches --bench envs -- render
//! ```

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use rand::{rngs::StdRng, Rng, SeedableRng};
use rlatte_envs::render::{GlBackend, RenderConfig, Renderer, VisualMode};
use rlatte_envs::{DmcConfig, DmcEnv, Env, Task};

/// Actions replayed by the step benches.
const EPISODE: usize = 1000;

fn actions(env: &DmcEnv) -> Vec<Vec<f32>> {
    let spec = env.spec();
    let mut rng = StdRng::seed_from_u64(0);
    (0..EPISODE)
        .map(|_| {
            (0..spec.action_dim())
                .map(|i| rng.gen_range(spec.action_low[i]..=spec.action_high[i]))
                .collect()
        })
        .collect()
}

fn env(task: Task) -> DmcEnv {
    DmcEnv::new(&DmcConfig::state(task)).expect("DMC models (cargo xtask setup)")
}

fn bench_envs(c: &mut Criterion) {
    let mut group = c.benchmark_group("envs");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(500));

    for task in Task::ALL {
        let name = task.name();

        let mut e = env(task);
        let acts = actions(&e);
        e.reset(0).unwrap();
        let n_sub = e.n_sub_steps();
        let mut k = 0;
        group.bench_function(format!("{name}_physics"), |b| {
            b.iter(|| {
                if k == EPISODE {
                    e.reset(0).unwrap();
                    k = 0;
                }
                let p = e.physics_mut();
                for (c, &a) in p.data_mut().ctrl_mut().iter_mut().zip(&acts[k]) {
                    *c = f64::from(a);
                }
                p.raw_steps(n_sub);
                k += 1;
            })
        });

        let mut e = env(task);
        e.reset(0).unwrap();
        let mut k = 0;
        group.bench_function(format!("{name}_physics_dmc"), |b| {
            b.iter(|| {
                if k == EPISODE {
                    e.reset(0).unwrap();
                    k = 0;
                }
                let p = e.physics_mut();
                for (c, &a) in p.data_mut().ctrl_mut().iter_mut().zip(&acts[k]) {
                    *c = f64::from(a);
                }
                p.step(n_sub).unwrap();
                k += 1;
            })
        });

        let mut e = env(task);
        e.reset(0).unwrap();
        let mut k = 0;
        group.bench_function(format!("{name}_step"), |b| {
            b.iter(|| {
                if k == EPISODE {
                    e.reset(0).unwrap();
                    k = 0;
                }
                let s = e.step(&acts[k]).unwrap();
                k += 1;
                s.reward
            })
        });

        let mut e = env(task);
        e.reset(0).unwrap();
        for size in [84usize, 100] {
            for mode in [VisualMode::Faithful, VisualMode::Fast] {
                let cfg = RenderConfig {
                    width: size,
                    height: size,
                    backend: GlBackend::Auto,
                    mode,
                    ..Default::default()
                };
                let mut r = Renderer::new(e.physics().model(), &cfg).expect("renderer");
                let id = format!(
                    "{}_{}",
                    r.backend().name(),
                    if mode == VisualMode::Fast {
                        "fast"
                    } else {
                        "faithful"
                    }
                );
                let mut out = Vec::new();
                group.bench_with_input(
                    BenchmarkId::new(format!("{name}_render_{size}"), id),
                    &size,
                    |b, _| {
                        b.iter(|| {
                            r.render(e.physics_mut().data_mut(), &mut out).unwrap();
                            out[0]
                        })
                    },
                );
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench_envs);
criterion_main!(benches);
