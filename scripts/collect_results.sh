#!/usr/bin/env bash
# Copy the small files of every run folder under RUNS_ROOT into DEST (one
# folder per run, same names), so learning curves survive a change of machine
# and `rlatte plot DEST/*` redraws them from the repository alone. Never
# copies checkpoints or replays. Usage: scripts/collect_results.sh RUNS_ROOT DEST
set -euo pipefail
src=${1:?usage: collect_results.sh RUNS_ROOT DEST}
dest=${2:?usage: collect_results.sh RUNS_ROOT DEST}
mkdir -p "$dest"
for run in "$src"/*/; do
    [ -f "$run/config.ron" ] || continue
    name=$(basename "$run")
    mkdir -p "$dest/$name"
    for f in config.ron eval.csv train.csv dreamer.csv git_commit.txt machine.csv DONE; do
        if [ -f "$run/$f" ]; then
            cp "$run/$f" "$dest/$name/.$f.tmp" && mv "$dest/$name/.$f.tmp" "$dest/$name/$f"
        fi
    done
done
