#!/usr/bin/env python3
"""PyTorch reference of rlatte's encoders and policy log-prob; writes the
fixtures that crates/rlatte-encoder/tests/fixtures.rs compares against.

Run by hand, never by CI:

    cargo run -p rlatte-encoder --example export_fixture_weights -- /tmp/rlatte-fixture-weights
    python3 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install torch safetensors numpy
    /tmp/torchvenv/bin/python scripts/make_encoder_fixtures.py /tmp/rlatte-fixture-weights

The weights come from the Rust exporter (seeded, so the Rust test rebuilds
them); the inputs are regenerated from the formulas in
crates/rlatte-encoder/tests/common/mod.rs; only outputs are stored.
The networks below follow docs/encoders.md (SAC-AE/RAD pixel encoder,
R-LAtte and its ablations), written independently in PyTorch.
"""
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

BATCH, FRAMES, SIZE, ACTION_DIM = 2, 3, 84, 6
VARIANTS = ["full", "stack-then-encode", "hadamard-before", "hadamard-after", "add", "concat"]
OUT = os.path.join(os.path.dirname(__file__), "..", "crates", "rlatte-encoder", "tests", "fixtures", "torch_outputs.json")


def observation():
    n = BATCH * 3 * FRAMES * SIZE * SIZE
    i = np.arange(n, dtype=np.int64)
    v = ((i * 1103515245 + 12345) >> 8) % 256
    return torch.tensor(v, dtype=torch.float32).reshape(BATCH, 3 * FRAMES, SIZE, SIZE)


def conv(x, w, name, stride, relu=True):
    y = F.conv2d(x, w[name + ".weight"], w[name + ".bias"], stride=stride)
    return torch.relu(y) if relu else y


def head(h, w, tanh=True):
    h = h.flatten(1) @ w["head.fc.weight"].t() + w["head.fc.bias"]
    h = F.layer_norm(h, (h.shape[-1],), w["head.ln.weight"], w["head.ln.bias"], eps=1e-5)
    return torch.tanh(h) if tanh else h


def pixel(obs, w, num_layers=4):
    x = obs / 255.0
    for i in range(num_layers):
        x = conv(x, w, f"trunk.convs.{i}", 2 if i == 0 else 1)
    return head(x, w)


def spatial_softmax(x):
    b, c, hh, ww = x.shape
    return torch.softmax(x.reshape(b, c, hh * ww), dim=-1).reshape(b, c, hh, ww)


def rlatte(obs, w, variant, num_layers=3):
    x = obs / 255.0
    b = x.shape[0]
    if variant == "stack-then-encode":
        stacked = conv(x, w, "trunk.p", 2)
    else:
        # the same p on every frame (oldest first), outputs stacked on channels
        frames = [conv(x[:, 3 * k:3 * k + 3], w, "trunk.p", 2) for k in range(FRAMES)]
        stacked = torch.cat(frames, dim=1)
    xf, xg = stacked, stacked
    for i in range(num_layers):
        xf = conv(xf, w, f"trunk.f.{i}", 1)
        xg = conv(xg, w, f"trunk.g.{i}", 1)
    q = lambda t: conv(t, w, "trunk.q", 1, relu=False)
    v = lambda t: conv(t, w, "trunk.v", 1, relu=False)
    h = lambda t: conv(t, w, "trunk.h", 1, relu=False)
    if variant == "hadamard-before":
        xhat = h(spatial_softmax(q(xf) * xg))
    elif variant == "hadamard-after":
        xhat = h(spatial_softmax(q(xg)) * v(xf))
    else:
        xhat = h(spatial_softmax(q(xf) * xg) * v(xf))
    if variant == "add":
        out = xf + xhat
    elif variant == "concat":
        out = torch.cat([xf, xhat], dim=1)
    else:
        out = xf + w["trunk.sigma"].reshape(1, -1, 1, 1) * xhat
    return head(out, w)


def policy():
    n = BATCH * ACTION_DIM
    i = torch.arange(n, dtype=torch.float64)
    f32 = lambda t: t.float().reshape(BATCH, ACTION_DIM)
    mu, raw, eps = f32(0.8 * torch.sin(0.37 * i)), f32(1.5 * torch.cos(0.23 * i)), f32(1.2 * torch.sin(1.7 * i + 0.3))
    log_std = -10.0 + 0.5 * (2.0 - (-10.0)) * (torch.tanh(raw) + 1.0)
    u = mu + log_std.exp() * eps
    a = torch.tanh(u)
    log_prob = (-0.5 * eps.pow(2) - log_std).sum(-1, keepdim=True) - 0.5 * math.log(2 * math.pi) * ACTION_DIM
    log_prob = log_prob - torch.log(1 - a.pow(2) + 1e-6).sum(-1, keepdim=True)
    return a, log_prob, torch.tanh(mu)


def main():
    wdir = sys.argv[1] if len(sys.argv) > 1 else "/tmp/rlatte-fixture-weights"
    obs = observation()
    out = {"source": f"scripts/make_encoder_fixtures.py, torch {torch.__version__}, float32, batch {BATCH}, 3 frames, 84x84"}
    with torch.no_grad():
        w = load_file(os.path.join(wdir, "pixel.safetensors"))
        out["pixel"] = pixel(obs, w).flatten().tolist()
        for variant in VARIANTS:
            w = load_file(os.path.join(wdir, f"rlatte-{variant}.safetensors"))
            out[f"rlatte-{variant}"] = rlatte(obs, w, variant).flatten().tolist()
        a, lp, mode = policy()
        out["policy.action"], out["policy.log_prob"], out["policy.mode"] = a.flatten().tolist(), lp.flatten().tolist(), mode.flatten().tolist()
    rust_path = os.path.join(wdir, "rust_outputs.json")
    if os.path.exists(rust_path):
        rust = json.load(open(rust_path))
        for k, v in rust.items():
            d = np.max(np.abs(np.array(v) - np.array(out[k])))
            print(f"{k:28s} max |rust - torch| = {d:.3e}")
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", os.path.normpath(OUT))


if __name__ == "__main__":
    main()
