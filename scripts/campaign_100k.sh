#!/usr/bin/env bash
# Start or resume issue 16's learning-results campaign on one task: 100k env
# steps, SAC:State, R-LAtte, SAC:Pixel and DrQ, seed 1 of all four first, then
# seed 2, then seed 3; two runs at a time, one thread each (JOBS=1 THREADS=2
# in the environment: one run at a time on two threads, so that the first
# unfinished run ends sooner on a machine that may not last; SEEDS="3"
# ENCODERS=rlatte,drq: only those runs, e.g. the ones a lost machine left
# unfinished, whose finished siblings are in the repository; AUG=crop or
# AUG=shift: every pixel run with that augmentation, labelled e.g.
# `rlatte-crop`). Finished runs are
# skipped and unfinished ones resumed from their checkpoint, so run it again
# after any interruption (SIGTERM/SIGINT stop it cleanly).
# Usage: scripts/campaign_100k.sh TASK [RUNS_ROOT] [PRECISION]
#   TASK       cartpole_swingup or ball_in_cup_catch (needs
#              configs/campaigns/<TASK>_100k.ron)
#   RUNS_ROOT  where the run folders live, outside the repository
#              [default: $HOME/rlatte-runs/<TASK>-100k]
#   PRECISION  f32 or bf16 convolutions [default: bf16 where the CPU has
#              AMX-BF16, else f32]; bf16 runs are labelled `-bf16`.
# Then: scripts/collect_results.sh RUNS_ROOT results/<TASK>_100k
# Building beside it: where the kernel groups processes by session
# (/proc/sys/kernel/sched_autogroup_enabled = 1), `nice` alone does not give
# the runs priority over a build in another session; `echo 19 >
# /proc/self/autogroup` in the building shell does (docs/results.md).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
task=${1:?usage: campaign_100k.sh TASK [RUNS_ROOT] [PRECISION]}
config="configs/campaigns/${task}_100k.ron"
if [ ! -f "$repo/$config" ]; then
    echo "no $config: the campaign overlay of $task is missing" >&2
    exit 2
fi
root=${2:-$HOME/rlatte-runs/${task}-100k}
if [ -n "${3:-}" ]; then
    precision=$3
elif grep -q amx_bf16 /proc/cpuinfo; then
    precision=bf16
else
    precision=f32
fi
cd "$repo"
cargo xtask setup
cargo build --release -p rlatte-cli
# a copy: rebuilding target/ while the sweep runs must not pull its binary away
mkdir -p "$root"
bin="$root/rlatte-$(git rev-parse --short HEAD)"
cp target/release/rlatte "$bin.tmp" && mv "$bin.tmp" "$bin"
export RAYON_NUM_THREADS=${THREADS:-1}
export LD_LIBRARY_PATH="$repo/.mujoco/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export RLATTE_DMC_MODELS=${RLATTE_DMC_MODELS:-$repo/.mujoco/dmc/suite}
aug=()
if [ -n "${AUG:-}" ]; then
    aug=(--aug "$AUG")
fi
for seed in ${SEEDS:-1 2 3}; do
    "$bin" sweep --tasks "$task" \
        --encoders "${ENCODERS:-state,rlatte,pixel,drq}" --seeds "$seed" --jobs "${JOBS:-2}" \
        --config "$config" "${aug[@]}" \
        --conv-precision "$precision" --runs-root "$root"
done
