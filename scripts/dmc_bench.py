#!/usr/bin/env python3
"""Times dm_control on the work of `cargo bench --bench envs` (run by hand, never by CI).

Per task, with dm_control 1.0.50 / MuJoCo 3.17.0 on the same machine:
  physics  raw `mujoco.mj_step(model, data, n_sub_steps)` with ctrl written (one control step)
  step     `env.step(action)` of the suite environment (state observations), reset every 1000
  render   `physics.render(size, size, camera_id=0)` at 84 and 100 (dm_control's own visual
           settings; the backend is MUJOCO_GL)
Physics and step rates are per second of the thread's CPU time (time.thread_time, as the Rust
benches), so other jobs on a shared machine do not inflate them; render rates are per second of
wall time (llvmpipe draws on worker threads). Actions: 1000 seeded uniform actions, replayed. Prints a table and, with --json, writes one
object per task.

Usage: MUJOCO_GL=egl python scripts/dmc_bench.py [--seconds 2] [--json out.json] [--tasks a,b]
       python scripts/dmc_bench.py --load out.json --criterion target/criterion [--backend egl]
The second form times nothing: it reads dm_control figures saved with --json and the criterion
estimates of `cargo bench -p rlatte-benches --bench envs`, and prints the comparison tables
(markdown) of docs/benchmarks.md.
"""

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


TASKS = [
    ("cartpole", "swingup"), ("walker", "walk"), ("cheetah", "run"), ("finger", "spin"),
    ("reacher", "easy"), ("ball_in_cup", "catch"), ("hopper", "stand"),
]
EPISODE = 1000


def rate(fn, seconds, clock=time.perf_counter):
    """Calls fn() until `seconds` of `clock` have passed (after a short warm-up); returns calls
    per second of that clock."""
    t_end = clock() + 0.3
    while clock() < t_end:
        fn()
    n, t0 = 0, clock()
    while True:
        for _ in range(20):
            fn()
        n += 20
        dt = clock() - t0
        if dt >= seconds:
            return n / dt


def criterion_rate(root, bench_id):
    """Iterations per second from criterion's median estimate of `envs/<bench_id>`, or None."""
    path = os.path.join(root, "envs", *bench_id.split("/"), "new", "estimates.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        ns = json.load(f)["median"]["point_estimate"]
    return 1e9 / ns


def compare(dmc_rows, root, backend):
    """Prints the step and render tables: Rust (criterion) against dm_control."""
    print("| task | raw mj_step /s | dm-style physics /s | Rust step /s | step / raw physics "
          "| step / dm-style physics | dm_control env.step /s | Rust / dm_control |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for row in dmc_rows:
        t = row["task"]
        phys, step = criterion_rate(root, f"{t}_physics"), criterion_rate(root, f"{t}_step")
        legacy = criterion_rate(root, f"{t}_physics_dmc")
        if phys is None or step is None:
            continue
        legacy_s = f"{legacy:,.0f}" if legacy else "-"
        legacy_r = f"{legacy / step:.2f}x" if legacy else "-"
        print(f"| {t} | {phys:,.0f} | {legacy_s} | {step:,.0f} | {phys / step:.2f}x | {legacy_r} | "
              f"{row['step_per_s']:,.0f} | {step / row['step_per_s']:.2f}x |")
    print()
    print(f"| task | size | Rust faithful /s ({backend}) | Rust fast /s ({backend}) "
          f"| dm_control /s ({row['mujoco_gl']}) | faithful / dm_control | fast / faithful |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for row in dmc_rows:
        t = row["task"]
        for size in (84, 100):
            faithful = criterion_rate(root, f"{t}_render_{size}/{backend}_faithful")
            fast = criterion_rate(root, f"{t}_render_{size}/{backend}_fast")
            if faithful is None or fast is None:
                continue
            ref = row[f"render_{size}_per_s"]
            print(f"| {t} | {size} | {faithful:.1f} | {fast:.1f} | {ref:.1f} | "
                  f"{faithful / ref:.2f}x | {fast / faithful:.1f}x |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--json")
    ap.add_argument("--tasks", default="")
    ap.add_argument("--load", help="dm_control figures saved earlier with --json")
    ap.add_argument("--criterion", help="criterion folder (target/criterion) to compare with")
    ap.add_argument("--backend", default="egl", help="backend of the Rust render benches")
    ap.add_argument("--no-render", action="store_true", help="time physics and env.step only")
    args = ap.parse_args()
    if args.load:
        with open(args.load) as f:
            rows = json.load(f)
        compare(rows, args.criterion or "target/criterion", args.backend)
        return
    import mujoco  # dm_control's own MuJoCo; imported here so --load needs neither
    import numpy as np
    from dm_control import suite

    wanted = set(filter(None, args.tasks.split(",")))
    results = []
    for domain, task in TASKS:
        name = f"{domain}_{task}"
        if wanted and name not in wanted:
            continue
        env = suite.load(domain, task, task_kwargs={"random": 0})
        spec = env.action_spec()
        rng = np.random.default_rng(0)
        actions = rng.uniform(spec.minimum, spec.maximum, size=(EPISODE,) + spec.shape)
        n_sub = env._n_sub_steps  # physics steps per control step
        physics = env.physics
        model, data = physics.model.ptr, physics.data.ptr

        env.reset()
        k = [0]

        def raw():
            if k[0] == EPISODE:
                env.reset()
                k[0] = 0
            data.ctrl[:] = actions[k[0]]
            mujoco.mj_step(model, data, n_sub)
            k[0] += 1

        physics_rate = rate(raw, args.seconds, time.thread_time)

        env.reset()
        k[0] = 0

        def step():
            if k[0] == EPISODE:
                env.reset()
                k[0] = 0
            env.step(actions[k[0]])
            k[0] += 1

        step_rate = rate(step, args.seconds, time.thread_time)

        env.reset()
        renders = {}
        for size in (84, 100):
            if args.no_render:
                renders[size] = float("nan")
                continue
            renders[size] = rate(lambda: physics.render(size, size, camera_id=0), args.seconds)
        row = {"task": name, "n_sub_steps": n_sub, "physics_per_s": physics_rate,
               "step_per_s": step_rate, "render_84_per_s": renders[84],
               "render_100_per_s": renders[100], "mujoco_gl": os.environ["MUJOCO_GL"]}
        results.append(row)
        print(f"{name:18s} physics {physics_rate:9.0f}/s cpu  env.step {step_rate:8.0f}/s cpu  "
              f"render84 {renders[84]:6.1f}/s  render100 {renders[100]:6.1f}/s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    if args.criterion:
        print()
        compare(results, args.criterion, args.backend)


if __name__ == "__main__":
    main()
