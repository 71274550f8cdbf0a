#!/usr/bin/env bash
# Issue 16's cartpole swingup campaign (the first task): scripts/campaign_100k.sh
# with TASK = cartpole_swingup and the runs root it has always used.
# Usage: scripts/campaign_cartpole_100k.sh [RUNS_ROOT] [PRECISION]
#   RUNS_ROOT  [default: $HOME/rlatte-runs/cartpole100k]
# Then: scripts/collect_results.sh RUNS_ROOT results/cartpole_swingup_100k
set -euo pipefail
exec "$(dirname "$0")/campaign_100k.sh" cartpole_swingup "${1:-$HOME/rlatte-runs/cartpole100k}" "${2:-}"
