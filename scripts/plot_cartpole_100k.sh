#!/usr/bin/env bash
# Redraw every figure and table of the 100k cartpole swingup campaign
# (docs/results.md) from the committed run files:
#   docs/figures/cartpole_100k.{png,svg,md}     every run, one line per label (bf16
#                                               and fp32 apart), table at 100k
#   docs/figures/cartpole_100k_80k.md           the same table at 80k
#   docs/figures/cartpole_100k_train.{png,svg}  q1_mean, alpha, entropy, |sigma|
#   docs/figures/cartpole_100k_fig2.{png,svg,md} Figure 2's panel: R-LAtte vs
#                                               SAC:Pixel vs SAC:State
#   docs/figures/cartpole_100k_fig3.{png,svg,md} Figure 3's panel: R-LAtte vs DrQ,
#                                               published DrQ and Dreamer marked
# In the two paper panels each agent is three seeds, pooled across precisions
# where it has to be: R-LAtte and DrQ are their bf16 seeds 1 and 2 (AMX Xeon)
# and their fp32 seed 3 (AVX2 EPYC; the bf16 seed-3 runs were lost with the
# Xeon); SAC:Pixel is its bf16 seeds 1-3, SAC:State seeds 1-3 (no convs).
# R-LAtte's fp32 seed 1, a precision check, is in the first figure only.
#
# Usage: scripts/plot_cartpole_100k.sh [RESULTS [FIGURES]]
# The rlatte command is `cargo xtask` (which builds it) unless RLATTE names a
# built binary, e.g. RLATTE=target/debug/rlatte.
set -euo pipefail
res=${1:-results/cartpole_swingup_100k}
fig=${2:-docs/figures}
read -r -a rlatte <<< "${RLATTE:-cargo xtask}"

# The one run folder of LABEL and SEED under $res.
run() {
    local found=("$res"/cartpole_swingup__"$1"__s"$2"__*)
    if [ "${#found[@]}" -ne 1 ] || [ ! -d "${found[0]}" ]; then
        echo "plot_cartpole_100k.sh: expected one run folder $res/cartpole_swingup__$1__s$2__*, found ${found[*]}" >&2
        exit 1
    fi
    printf '%s\n' "${found[0]}"
}

refs=(
    --reference "cartpole_swingup:State SAC, published (100k)=835"
    --reference "cartpole_swingup:pixel SAC, published (100k)=419"
    --reference "cartpole_swingup:DrQ, published (100k)=759"
    --reference "cartpole_swingup:Dreamer, published (100k)=326"
)

"${rlatte[@]}" plot "$res" --out "$fig/cartpole_100k.png" --table-at 100000 "${refs[@]}" \
    --train-metrics q1_mean,alpha,entropy,sigma_abs_mean
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"${rlatte[@]}" plot "$res" --out "$tmp/at80k.png" --table-at 80000 "${refs[@]}"
mv "$tmp/at80k.md" "$fig/cartpole_100k_80k.md"

# One assignment each, so that a missing or doubled folder stops the script.
r1=$(run rlatte-bf16 1); r2=$(run rlatte-bf16 2); r3=$(run rlatte 3)
p1=$(run pixel-bf16 1); p2=$(run pixel-bf16 2); p3=$(run pixel-bf16 3)
s1=$(run state 1); s2=$(run state 2); s3=$(run state 3)
d1=$(run drq-bf16 1); d2=$(run drq-bf16 2); d3=$(run drq 3)
pool_rlatte=(--relabel rlatte-bf16=R-LAtte --relabel rlatte=R-LAtte)

"${rlatte[@]}" plot "$r1" "$r2" "$r3" "$p1" "$p2" "$p3" "$s1" "$s2" "$s3" \
    "${pool_rlatte[@]}" --relabel pixel-bf16=SAC:Pixel --relabel state=SAC:State \
    --reference "cartpole_swingup:State SAC, published (100k)=835" \
    --reference "cartpole_swingup:pixel SAC, published (100k)=419" \
    --out "$fig/cartpole_100k_fig2.png" --table-at 100000

"${rlatte[@]}" plot "$r1" "$r2" "$r3" "$d1" "$d2" "$d3" \
    "${pool_rlatte[@]}" --relabel "drq-bf16=DrQ (batch 128)" --relabel "drq=DrQ (batch 128)" \
    --reference "cartpole_swingup:DrQ, published (100k)=759" \
    --reference "cartpole_swingup:Dreamer, published (100k)=326" \
    --out "$fig/cartpole_100k_fig3.png" --table-at 100000
