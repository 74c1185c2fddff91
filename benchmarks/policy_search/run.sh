#!/usr/bin/env bash
# Policy-search comparison: linear policy, true simulator; small budgets for a busy 2-core machine.
# Usage: bash benchmarks/policy_search/run.sh OUTDIR   (each run in OUTDIR/sim-TASK-OPT/, its stderr in .log beside it)
# Table: python benchmarks/policy_search/table.py OUTDIR/sim-cartpole-swingup OUTDIR/sim-reacher-easy
set -euo pipefail
OUT=$(realpath -m "${1:?usage: run.sh OUTDIR}")
cd "$(dirname "$0")/../.."
mkdir -p "$OUT"
for task in cartpole-swingup reacher-easy; do
  H=125; [ $task = reacher-easy ] && H=100
  for opt in local hooke-jeeves nelder-mead ga cem es openai-es cmaes; do
    extra=(); pop=(--population 16)
    case $opt in cem) extra=(--opt min_std=0.05);; hooke-jeeves|nelder-mead) pop=();; esac
    dir="$OUT/sim-$task-$opt"
    [ -e "$dir/results.json" ] && continue
    rm -rf "$dir"   # a run cut short: redone
    python scripts/policy_search.py --task $task --model sim --optimizer $opt --policy linear \
      --generations 20 "${pop[@]}" "${extra[@]}" --rollouts 4 --horizon $H --episodes 5 --seed 0 --threads 1 \
      --rerun off --out "$dir" 2> "$dir.log" | tail -1
  done
done
