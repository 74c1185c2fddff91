#!/usr/bin/env bash
# PlaNet's "CEM + true simulator" row at the cpu budget, and iCEM / MPPI at a tenth of CEM's evaluations.
# Usage: [TASKS="a b"] bash benchmarks/sim_table.sh OUTDIR [optimizer ...]   (default: cem icem mppi, six tasks;
# also mppi-t2 and icem-400, iCEM at CEM's budget)
# Each run's results in OUTDIR/OPT-TASK/results.json, its stderr in OUTDIR/OPT-TASK.log.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: sim_table.sh OUTDIR [optimizer ...]}
mkdir -p "$OUT"
shift

OPTS=("$@")
[ $# -eq 0 ] && OPTS=(cem icem mppi)
read -r -a TASKS <<< "${TASKS:-cartpole-swingup reacher-easy finger-spin cheetah-run walker-walk cup-catch}"
for opt in "${OPTS[@]}"; do
  case "$opt" in
    cem)  FLAGS=(--preset cpu) ;;                                          # N=100, K=10, I=4: 400 evaluations
    icem) FLAGS=(--preset cpu --population 16 --elites 4 --iterations 3) ;; # 16+12+10 = 38 evaluations
    mppi) FLAGS=(--preset cpu --population 10 --elites 10 --iterations 4) ;; # 40 evaluations
    mppi-t2) FLAGS=(--preset cpu --population 10 --elites 10 --iterations 4 --opt temperature=2) ;; # TD-MPC2's weights
    icem-400) FLAGS=(--preset cpu --population 135) ;;  # 135+108+86+69 = 398 evaluations: CEM's budget
  esac
  for task in "${TASKS[@]}"; do
    dir="$OUT/$opt-$task"
    [ -e "$dir/results.json" ] && [ "$(python -c "import json;print(len(json.load(open('$dir/results.json'))['returns']))")" = 5 ] && continue
    rm -rf "$dir"   # a run cut short: its episodes are redone
    python scripts/run_mpc.py --task "$task" --model sim --optimizer "${opt%%-*}" "${FLAGS[@]}" --episodes 5 \
      --threads 1 --rerun off --out "$dir" 2> "$dir.log" | tail -1   # stderr (progress, warnings) kept beside it
  done
done
