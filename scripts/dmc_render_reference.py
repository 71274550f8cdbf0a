#!/usr/bin/env python3
"""Reference frames from dm_control for the Rust render tests (run by hand, never by CI).

For each of the seven DMC tasks: load it with dm_control 1.0.50 (MuJoCo 3.17.0), reset with
task_kwargs random=SEED, render camera 0 at SIZE x SIZE with `physics.render` (dm_control's
default scene options and flags), and save

  crates/rlatte-envs/tests/fixtures/render/<task>.png   the frame (RGB, rows top to bottom)
  crates/rlatte-envs/tests/fixtures/render/<task>.json  the physics state: qpos, qvel, act, and
      every visual model value the task changed from the XML (e.g. reacher's target position),
      as {"field": name, "index": i, "value": [...]} rows.

The Rust test (tests/render_egl.rs, tests/render_osmesa.rs) loads the same XML, applies the
model values, sets qpos/qvel, runs mj_forward, renders, and compares.

Usage (a venv with mujoco==3.17.0 dm-control==1.0.50, e.g. from /tmp/wheels):
  MUJOCO_GL=egl python scripts/dmc_render_reference.py [--size 84] [--seed 0]
"""

import argparse
import json
import os
import struct
import zlib

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

TASKS = [
    ("cartpole", "swingup"),
    ("walker", "walk"),
    ("cheetah", "run"),
    ("finger", "spin"),
    ("reacher", "easy"),
    ("ball_in_cup", "catch"),
    ("hopper", "stand"),
]

# Model arrays that change what a frame shows; any entry a task's reset changed is recorded.
VISUAL_FIELDS = [
    "geom_pos", "geom_quat", "geom_size", "geom_rgba", "geom_matid",
    "site_pos", "site_quat", "site_size", "site_rgba",
    "body_pos", "body_quat", "mat_rgba",
    "cam_pos", "cam_quat", "cam_fovy",
    "light_pos", "light_dir", "light_diffuse", "light_ambient", "light_specular",
]

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "crates", "rlatte-envs", "tests", "fixtures", "render")


def write_png(path, rgb):
    """Writes an (h, w, 3) uint8 array as an RGB PNG with only the standard library."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    png = (b"\x89PNG\r\n\x1a\n"
           + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9))
           + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(png)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for domain, task in TASKS:
        name = f"{domain}_{task}"
        env = suite.load(domain, task, task_kwargs={"random": args.seed})
        fresh = suite.load(domain, task, task_kwargs={"random": args.seed}).physics.model
        env.reset()
        physics = env.physics
        overrides = []
        for field in VISUAL_FIELDS:
            now = np.asarray(getattr(physics.model, field))
            base = np.asarray(getattr(fresh, field))
            if now.shape != base.shape:
                raise SystemExit(f"{name}: {field} changed shape")
            if now.size == 0:
                continue
            rows = now.reshape(now.shape[0], -1)
            brows = base.reshape(base.shape[0], -1)
            for i in range(rows.shape[0]):
                if not np.array_equal(rows[i], brows[i]):
                    overrides.append({"field": field, "index": i,
                                      "value": [float(v) for v in rows[i]]})
        frame = physics.render(height=args.size, width=args.size, camera_id=0)
        write_png(os.path.join(args.out, f"{name}.png"), frame)
        state = {
            "task": name,
            "seed": args.seed,
            "width": args.size,
            "height": args.size,
            "camera": 0,
            "mujoco_gl": os.environ["MUJOCO_GL"],
            "qpos": [float(v) for v in physics.data.qpos],
            "qvel": [float(v) for v in physics.data.qvel],
            "act": [float(v) for v in physics.data.act],
            "model": overrides,
        }
        with open(os.path.join(args.out, f"{name}.json"), "w") as f:
            json.dump(state, f, indent=1)
        print(f"{name}: {len(overrides)} model override(s), mean pixel {frame.mean():.1f}")


if __name__ == "__main__":
    main()
