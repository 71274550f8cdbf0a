#!/usr/bin/env python3
"""Times dm_control on the work of `cargo bench --bench envs` (run by hand, never by CI).

Per task, with dm_control 1.0.50 / MuJoCo 3.17.0 on the same machine:
  physics  raw `mujoco.mj_step(model, data, n_sub_steps)` with ctrl written (one control step)
  step     `env.step(action)` of the suite environment (state observations), reset every 1000
  render   `physics.render(size, size, camera_id=0)` at 84 and 100 (dm_control's own visual
           settings; the backend is MUJOCO_GL)
Actions: 1000 seeded uniform actions, replayed. Prints a table and, with --json, writes one
object per task.

Usage: MUJOCO_GL=egl python scripts/dmc_bench.py [--seconds 2] [--json out.json] [--tasks a,b]
"""

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

TASKS = [
    ("cartpole", "swingup"), ("walker", "walk"), ("cheetah", "run"), ("finger", "spin"),
    ("reacher", "easy"), ("ball_in_cup", "catch"), ("hopper", "stand"),
]
EPISODE = 1000


def rate(fn, seconds):
    """Calls fn() until `seconds` have passed (after a short warm-up); returns calls per second."""
    t_end = time.perf_counter() + 0.3
    while time.perf_counter() < t_end:
        fn()
    n, t0 = 0, time.perf_counter()
    while True:
        for _ in range(20):
            fn()
        n += 20
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--json")
    ap.add_argument("--tasks", default="")
    args = ap.parse_args()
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

        physics_rate = rate(raw, args.seconds)

        env.reset()
        k[0] = 0

        def step():
            if k[0] == EPISODE:
                env.reset()
                k[0] = 0
            env.step(actions[k[0]])
            k[0] += 1

        step_rate = rate(step, args.seconds)

        env.reset()
        renders = {}
        for size in (84, 100):
            renders[size] = rate(lambda: physics.render(size, size, camera_id=0), args.seconds)
        row = {"task": name, "n_sub_steps": n_sub, "physics_per_s": physics_rate,
               "step_per_s": step_rate, "render_84_per_s": renders[84],
               "render_100_per_s": renders[100], "mujoco_gl": os.environ["MUJOCO_GL"]}
        results.append(row)
        print(f"{name:18s} physics {physics_rate:9.0f}/s  env.step {step_rate:8.0f}/s  "
              f"render84 {renders[84]:6.1f}/s  render100 {renders[100]:6.1f}/s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
