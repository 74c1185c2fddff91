#!/usr/bin/env bash
# Planner error vs model error: the same learned model planned at the cpu budget (N=100, I=4, warm start)
# and at PlaNet's (N=1000, I=10, no warm start), 25x the imagined transitions per decision.
# Usage: bash benchmarks/planner_budget.sh MODEL OUTDIR   (OUTDIR/cpu/results.json, OUTDIR/planet/results.json)
set -euo pipefail
MODEL=$(realpath "${1:?usage: planner_budget.sh MODEL OUTDIR}")
OUT=$(realpath -m "${2:?usage: planner_budget.sh MODEL OUTDIR}")
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
for preset in cpu planet; do
  episodes=5; [ $preset = planet ] && episodes=2
  [ -e "$OUT/$preset/results.json" ] && continue
  rm -rf "$OUT/$preset"   # a run cut short: redone
  python scripts/run_mpc.py --model "$MODEL" --optimizer cem --preset $preset --episodes $episodes --threads 1 \
    --rerun off --out "$OUT/$preset" 2> "$OUT/$preset.log" | tail -1
done
