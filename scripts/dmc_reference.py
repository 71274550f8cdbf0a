#!/usr/bin/env python3
"""Reference trajectories from dm_control for the rlatte-envs fidelity tests.

Run by hand (never by CI), with dm-control 1.0.50 and mujoco 3.17.0:

    python3 -m venv /tmp/dmcvenv
    /tmp/dmcvenv/bin/pip install mujoco==3.17.0 dm-control==1.0.50
    /tmp/dmcvenv/bin/python scripts/dmc_reference.py \
        --out crates/rlatte-envs/tests/fixtures

For each of the seven tasks it loads the dm_control environment with a fixed
task seed, resets it, records the physics state (qpos, qvel, the solver warm
start, the model values the task randomised) and the first observation, then
applies a fixed pseudo-random action sequence and records, per control step,
the action, reward, qpos, qvel and the state observation flattened in
get_observation's key order. One JSON file per task: <task>.json. The
numbers the task drew from numpy during reset are recorded too ("draws"),
so the Rust test can replay dm_control's reset itself with them.

Actions are float32 values (the Rust Env takes f32), drawn uniformly in the
action bounds, held for `hold` control steps, times `scale` (a scale above 1
makes some actions out of range: dm_control hands them to MuJoCo as given,
rlatte clips them first; both must give the same trajectory). Seeds were
chosen so that the all-or-nothing rewards (reacher, finger spin, ball in cup,
hopper's standing term) take both values during the trajectory; the script
checks that and fails otherwise.
"""

import argparse
import json
import os
import sys

import numpy as np

# dm_control's suite imports a renderer; none is needed here.
os.environ.setdefault("MUJOCO_GL", "egl")

from dm_control import suite  # noqa: E402

STEPS = 120

# name: (domain, task, reset seed, action seed, hold, scale, sparse check)
TASKS = {
    "cartpole_swingup": ("cartpole", "swingup", 7, 107, 5, 1.25, None),
    "walker_walk": ("walker", "walk", 3, 103, 1, 1.0, None),
    "cheetah_run": ("cheetah", "run", 5, 105, 1, 1.0, None),
    "finger_spin": ("finger", "spin", 10, 110, 10, 1.0, "binary"),
    "reacher_easy": ("reacher", "easy", 2, 102, 10, 1.0, "binary"),
    "ball_in_cup_catch": ("ball_in_cup", "catch", 5, 105, 10, 1.0, "binary"),
    "hopper_stand": ("hopper", "stand", 14, 114, 1, 1.25, "positive"),
}


class RecordingRandom:
    """Wraps the task's numpy RandomState and records every number it hands out.

    Each draw becomes {"u": [low, high, value]}, {"n": value} or {"r": value}
    (uniform, randn, rand), element by element for array draws, so the Rust
    test can replay dm_control's reset with the same numbers.
    """

    def __init__(self, random):
        self._random = random
        self.draws = []

    def uniform(self, low=0.0, high=1.0, size=None):
        out = self._random.uniform(low, high, size)
        shape = np.shape(out)
        for lo, hi, v in zip(np.ravel(np.broadcast_to(low, shape)),
                             np.ravel(np.broadcast_to(high, shape)), np.ravel(out)):
            self.draws.append({"u": [float(lo), float(hi), float(v)]})
        return out

    def randn(self, *shape):
        out = self._random.randn(*shape)
        self.draws.extend({"n": float(v)} for v in np.ravel(out))
        return out

    def rand(self, *shape):
        out = self._random.rand(*shape)
        self.draws.extend({"r": float(v)} for v in np.ravel(out))
        return out

    def __getattr__(self, name):
        raise AttributeError(f"RecordingRandom does not record `{name}`; add it")


def flat_obs(obs):
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def floats(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def model_values(name, physics):
    if name == "reacher_easy":
        return {"target_xy": floats(physics.named.model.geom_pos["target"][:2])}
    return {}


def reference(name):
    domain, task, seed, action_seed, hold, scale, check = TASKS[name]
    env = suite.load(domain, task, task_kwargs={"random": seed})
    physics = env.physics
    recorder = RecordingRandom(env.task.random)
    env.task._random = recorder
    ts = env.reset()
    draws = recorder.draws
    env.task._random = recorder._random
    spec = env.action_spec()
    initial = {
        "qpos": floats(physics.data.qpos),
        "qvel": floats(physics.data.qvel),
        "qacc_warmstart": floats(physics.data.qacc_warmstart),
        "model": model_values(name, physics),
        "observation": floats(flat_obs(ts.observation)),
        "draws": draws,
    }
    rng = np.random.RandomState(action_seed)
    steps = []
    action = None
    for t in range(STEPS):
        if t % hold == 0:
            raw = rng.uniform(spec.minimum, spec.maximum) * scale
            action = raw.astype(np.float32)
        ts = env.step(action.astype(np.float64))
        steps.append(
            {
                "action": floats(action),
                "reward": float(ts.reward),
                "qpos": floats(physics.data.qpos),
                "qvel": floats(physics.data.qvel),
                "observation": floats(flat_obs(ts.observation)),
            }
        )
    rewards = np.array([s["reward"] for s in steps])
    if check == "binary":
        ones = int((rewards == 1.0).sum())
        if not 0 < ones < STEPS:
            sys.exit(f"{name}: reward is 1 at {ones} of {STEPS} steps; choose other seeds")
    elif check == "positive":
        pos = int((rewards > 0).sum())
        if not 0 < pos < STEPS:
            sys.exit(f"{name}: standing at {pos} of {STEPS} steps; choose other seeds")
    return {
        "task": name,
        "dm_control": "1.0.50",
        "mujoco": "3.17.0",
        "reset_seed": seed,
        "action_seed": action_seed,
        "hold": hold,
        "action_scale": scale,
        "timestep": float(physics.timestep()),
        "n_sub_steps": int(env._n_sub_steps),
        "initial": initial,
        "steps": steps,
    }


def write(path, ref):
    head = {k: v for k, v in ref.items() if k != "steps"}
    with open(path, "w") as f:
        text = json.dumps(head, separators=(",", ":"))
        f.write(text[:-1] + ',"steps":[\n')
        f.write(",\n".join(json.dumps(s, separators=(",", ":")) for s in ref["steps"]))
        f.write("\n]}\n")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="crates/rlatte-envs/tests/fixtures")
    parser.add_argument("--task", action="append", choices=sorted(TASKS))
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for name in args.task or TASKS:
        ref = reference(name)
        path = os.path.join(args.out, f"{name}.json")
        write(path, ref)
        r = np.array([s["reward"] for s in ref["steps"]])
        print(f"{name}: {len(r)} steps, reward sum {r.sum():.4f}, min {r.min():.4f}, "
              f"max {r.max():.4f} -> {path} ({os.path.getsize(path)} bytes)")


if __name__ == "__main__":
    main()
