#!/usr/bin/env bash
# Start or resume issue 20's Dreamer runs: 100k env steps on one task,
# seeds 1 to 3 in order (one at a time, one thread: the other core is for the
# SAC campaign or for building), with configs/campaigns/dreamer_100k.ron.
# Finished runs are skipped and unfinished ones resumed from their
# checkpoint, so run it again after any interruption (SIGTERM/SIGINT stop it
# cleanly). The run folders go next to the SAC campaign's, so `plot` draws
# Dreamer on the same panel.
# Usage: scripts/campaign_dreamer_100k.sh TASK [RUNS_ROOT] [SEEDS]
#   TASK       e.g. cartpole_swingup
#   RUNS_ROOT  [default: $HOME/rlatte-runs/cartpole100k for cartpole_swingup,
#              else $HOME/rlatte-runs/<TASK>-100k]
#   SEEDS      [default: 1..3]
# Then: scripts/collect_results.sh RUNS_ROOT results/<TASK>_100k
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
task=${1:?usage: campaign_dreamer_100k.sh TASK [RUNS_ROOT] [SEEDS]}
if [ "$task" = cartpole_swingup ]; then
    default_root=$HOME/rlatte-runs/cartpole100k
else
    default_root=$HOME/rlatte-runs/${task}-100k
fi
root=${2:-$default_root}
seeds=${3:-1..3}
cd "$repo"
cargo xtask setup
cargo build --release -p rlatte-cli
# a copy: rebuilding target/ while the sweep runs must not pull its binary away
mkdir -p "$root"
bin="$root/rlatte-$(git rev-parse --short HEAD)"
cp target/release/rlatte "$bin.tmp" && mv "$bin.tmp" "$bin"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
export LD_LIBRARY_PATH="$repo/.mujoco/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export RLATTE_DMC_MODELS=${RLATTE_DMC_MODELS:-$repo/.mujoco/dmc/suite}
exec "$bin" sweep --tasks "$task" --encoders dreamer --seeds "$seeds" --jobs 1 \
    --config configs/campaigns/dreamer_100k.ron --runs-root "$root"
