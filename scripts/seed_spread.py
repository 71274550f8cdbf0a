#!/usr/bin/env python3
"""Spread across seeds of pooled agents, averaged over a window of evaluations.

Each AGENT argument is LABEL=RUN_DIR[,RUN_DIR...]: the run folders (each with
an eval.csv) whose seeds make up one agent, e.g. the bf16 seeds 1 and 2 and
the fp32 seed 3 of R-LAtte. At every evaluation step in [--from, --to] (a
multiple of --every) that all of an agent's runs have reached, takes the mean
and the population standard deviation of their returns; prints, per agent,
the average of those means, the average of those stds, and their ratio (the
relative spread), with the steps used. Standard library only.

Usage: scripts/seed_spread.py AGENT [AGENT ...] [--from 20000] [--to 100000] [--every 5000]
"""

import argparse
import csv
import os
import statistics
import sys


def returns(run_dir: str) -> dict:
    path = os.path.join(run_dir, "eval.csv")
    with open(path, newline="") as f:
        return {int(r["env_step"]): float(r["mean_return"]) for r in csv.DictReader(f)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("agents", nargs="+", metavar="LABEL=RUN_DIR[,RUN_DIR...]")
    ap.add_argument("--from", dest="lo", type=int, default=20000)
    ap.add_argument("--to", dest="hi", type=int, default=100000)
    ap.add_argument("--every", type=int, default=5000)
    args = ap.parse_args()

    print("| agent | seeds | evaluations | mean return | mean std over seeds | std / mean |")
    print("| --- | ---: | --- | ---: | ---: | ---: |")
    for spec in args.agents:
        label, sep, dirs = spec.partition("=")
        if not sep or not dirs:
            print(f"seed_spread.py: `{spec}` is not LABEL=RUN_DIR[,RUN_DIR...]", file=sys.stderr)
            return 2
        runs = [returns(d) for d in dirs.split(",")]
        steps = [s for s in range(args.lo, args.hi + 1, args.every) if all(s in r for r in runs)]
        if not steps:
            print(f"| {label} | {len(runs)} | none in range | – | – | – |")
            continue
        means = [statistics.mean(r[s] for r in runs) for s in steps]
        stds = [statistics.pstdev([r[s] for r in runs]) for s in steps]
        m, sd = statistics.mean(means), statistics.mean(stds)
        print(
            f"| {label} | {len(runs)} | {len(steps)}, {steps[0]}–{steps[-1]} "
            f"| {m:.1f} | {sd:.1f} | {sd / m:.3f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
