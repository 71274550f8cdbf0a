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
//! The physics and step benches measure the benchmark thread's CPU time
//! (`CLOCK_THREAD_CPUTIME_ID`), so that other jobs on a shared machine do not inflate them (they
//! are single-threaded); the render benches measure wall time, because llvmpipe draws on its own
//! worker threads. `scripts/dmc_bench.py` measures dm_control the same way.
//!
//! Both step benches replay the same 1000 seeded uniform actions and reset every 1000 steps (the
//! reset is inside the timing, 1/1000 of it). One process renders with one backend: the backend
//! is `MUJOCO_GL` (unset: EGL, else OSMesa), so run the suite once per backend:
//!
//! ```text
//! MUJOCO_GL=egl    cargo bench -p rlatte-benches --bench envs
//! MUJOCO_GL=osmesa cargo bench -p rlatte-benches --bench envs -- render
//! ```

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use std::time::Duration;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rand::{rngs::StdRng, Rng, SeedableRng};
use rlatte_envs::render::{GlBackend, RenderConfig, Renderer, VisualMode};
use rlatte_envs::{DmcConfig, DmcEnv, Env, Task};

/// CPU time of the calling thread (`clock_gettime(CLOCK_THREAD_CPUTIME_ID)`).
struct ThreadCpuTime;

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

extern "C" {
    fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
}

/// Linux's id of the per-thread CPU clock.
const CLOCK_THREAD_CPUTIME_ID: i32 = 3;

fn thread_cpu_ns() -> u64 {
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: ts is a valid timespec for the call to fill.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID) failed");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl Measurement for ThreadCpuTime {
    type Intermediate = u64;
    type Value = u64;

    fn start(&self) -> u64 {
        thread_cpu_ns()
    }
    fn end(&self, start: u64) -> u64 {
        thread_cpu_ns() - start
    }
    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }
    fn zero(&self) -> u64 {
        0
    }
    fn to_f64(&self, v: &u64) -> f64 {
        *v as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &CpuFormatter
    }
}

/// Prints CPU nanoseconds like wall times, marked as CPU time.
struct CpuFormatter;

impl ValueFormatter for CpuFormatter {
    fn scale_values(&self, typical: f64, values: &mut [f64]) -> &'static str {
        let (factor, unit) = if typical < 1e3 {
            (1.0, "ns cpu")
        } else if typical < 1e6 {
            (1e-3, "µs cpu")
        } else if typical < 1e9 {
            (1e-6, "ms cpu")
        } else {
            (1e-9, "s cpu")
        };
        values.iter_mut().for_each(|v| *v *= factor);
        unit
    }
    fn scale_throughputs(
        &self,
        _typical: f64,
        throughput: &Throughput,
        values: &mut [f64],
    ) -> &'static str {
        let n = match throughput {
            Throughput::Elements(n) | Throughput::Bytes(n) | Throughput::BytesDecimal(n) => {
                *n as f64
            }
        };
        values.iter_mut().for_each(|v| *v = n * 1e9 / *v);
        "elem/s cpu"
    }
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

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

/// `envs/<task>_physics`, `_physics_dmc`, `_step`, in thread CPU time.
fn bench_steps(c: &mut Criterion<ThreadCpuTime>) {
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
    }
    group.finish();
}

/// `envs/<task>_render_<size>/<backend>_<mode>`, in wall time.
fn bench_renders(c: &mut Criterion) {
    let mut group = c.benchmark_group("envs");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(500));
    for task in Task::ALL {
        let name = task.name();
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

criterion_group! {
    name = steps;
    config = Criterion::default().with_measurement(ThreadCpuTime);
    targets = bench_steps
}
criterion_group!(renders, bench_renders);
criterion_main!(steps, renders);
