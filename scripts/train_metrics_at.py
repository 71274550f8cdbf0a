#!/usr/bin/env python3
"""Training diagnostics of committed runs at chosen env steps, as a Markdown table.

For every run folder under ROOT (results/<campaign>/<task>__<label>__s<seed>__<stamp>),
averages SAC's update metrics of train.csv (alpha, entropy, q1_mean,
critic_loss by default) over the update rows within +-WINDOW env steps of
each step asked for, and prints one row per run and step. A run that has no
update row near a step, or no value of a metric there, shows "-". Standard library only; reads CSV
files and nothing else, so it runs on the committed results alone.

Usage: scripts/train_metrics_at.py [ROOT] [--at 20000,40000,...] [--window 2000]
                                   [--metrics alpha,entropy,q1_mean,critic_loss]
"""

import argparse
import csv
import os
import sys


def mean_cell(rows, metric: str) -> str:
    """Mean of `metric` over the rows that have a value for it ("-" if none
    does: e.g. sigma_abs_mean of an agent without R-LAtte's encoder)."""
    values = [float(r[metric]) for r in rows if r[metric] != ""]
    return f"{sum(values) / len(values):.3g}" if values else "-"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", default="results/cartpole_swingup_100k")
    ap.add_argument("--at", default="20000,40000,60000,80000,100000")
    ap.add_argument("--window", type=int, default=2000)
    ap.add_argument("--metrics", default="alpha,entropy,q1_mean,critic_loss")
    args = ap.parse_args()
    steps = [int(s) for s in args.at.split(",")]
    metrics = args.metrics.split(",")

    print("| run | env step | " + " | ".join(metrics) + " | update rows |")
    print("| --- | ---: | " + " | ".join("---:" for _ in metrics) + " | ---: |")
    for name in sorted(os.listdir(args.root)):
        path = os.path.join(args.root, name, "train.csv")
        if not os.path.isfile(path):
            continue
        parts = name.split("__")
        run = " ".join(parts[1:3]) if len(parts) >= 3 else name
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [m for m in metrics + ["kind", "env_step"] if m not in (reader.fieldnames or [])]
            if missing:
                print(f"{path}: no column {', '.join(missing)}", file=sys.stderr)
                return 1
            rows = [r for r in reader if r["kind"] == "update"]
        for at in steps:
            near = [r for r in rows if abs(int(r["env_step"]) - at) <= args.window]
            if not near:
                cells = ["-"] * len(metrics)
            else:
                cells = [mean_cell(near, m) for m in metrics]
            print(f"| {run} | {at} | " + " | ".join(cells) + f" | {len(near)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
