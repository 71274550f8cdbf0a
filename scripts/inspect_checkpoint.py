#!/usr/bin/env python3
"""Print parameters and their Adam state from an rlatte checkpoint.

Reads `agent.safetensors` with the standard library only (the safetensors
layout: an 8-byte little-endian header length, a JSON header, raw tensors).
For each parameter whose name contains one of the given substrings (default:
R-LAtte's attention branch and σ of the critic's encoder) it prints the
shape, the rms and max |value|, and, where the optimiser state is stored
(`opt.<name>.m` / `.v`), the rms gradient (√v) and the mean of |m| / √v over
the elements: about 1 when the gradient keeps its sign from update to
update, far below 1 when it is dominated by noise, in which case Adam moves
the parameter by much less than its learning rate per update.

Usage: scripts/inspect_checkpoint.py CHECKPOINT_DIR [SUBSTRING ...]
"""
import json
import math
import struct
import sys
from pathlib import Path

FORMATS = {"F32": "f", "F64": "d", "I64": "q", "I32": "i", "U32": "I", "U8": "B"}


def load(path):
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    header.pop("__metadata__", None)
    base = 8 + n

    def tensor(name):
        meta = header[name]
        start, end = meta["data_offsets"]
        fmt = FORMATS[meta["dtype"]]
        count = (end - start) // struct.calcsize(fmt)
        return struct.unpack(f"<{count}{fmt}", data[base + start : base + end]), meta["shape"]

    return header, tensor


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    ckpt = Path(sys.argv[1])
    wanted = sys.argv[2:] or ["trunk.sigma", "trunk.h.", "trunk.q.", "trunk.v.", "trunk.g.0.", "trunk.f.0.", "trunk.p."]
    header, tensor = load(ckpt / "agent.safetensors")
    names = sorted(
        k for k in header if k.startswith("critic/") and any(w in k for w in wanted)
    )
    print(f"{'parameter':<40} {'shape':<16} {'rms':>10} {'max|x|':>10} {'rms grad':>10} {'|m|/√v':>8}")
    for name in names:
        x, shape = tensor(name)
        rms = math.sqrt(sum(v * v for v in x) / len(x))
        big = max(abs(v) for v in x)
        grad = ratio = float("nan")
        if f"opt.{name}.m" in header and f"opt.{name}.v" in header:
            m, _ = tensor(f"opt.{name}.m")
            v, _ = tensor(f"opt.{name}.v")
            grad = math.sqrt(sum(v) / len(v))
            ratio = sum(abs(a) / (math.sqrt(b) + 1e-30) for a, b in zip(m, v)) / len(m)
        print(f"{name:<40} {str(shape):<16} {rms:>10.3g} {big:>10.3g} {grad:>10.3g} {ratio:>8.3f}")


if __name__ == "__main__":
    main()
