#!/usr/bin/env bash
# The same families searching a linear policy inside a learned cartpole model (imagined rollouts).
# Usage: bash benchmarks/policy_search/run_model.sh MODEL OUTDIR
#   MODEL: a train-model or online-loop folder (latest.pt and the dataset it names); the committed results
#   used the KL ablation's online run (python benchmarks/kl_ablation.py --runs RUNS ...: RUNS/data-run).
# Table: python benchmarks/policy_search/table.py OUTDIR/model
set -euo pipefail
MODEL=$(realpath "${1:?usage: run_model.sh MODEL OUTDIR}")
OUT=$(realpath -m "${2:?usage: run_model.sh MODEL OUTDIR}")
cd "$(dirname "$0")/../.."
mkdir -p "$OUT"
for opt in local hooke-jeeves nelder-mead ga cem es openai-es cmaes; do
  extra=(); pop=(--population 16)
  case $opt in cem) extra=(--opt min_std=0.05);; hooke-jeeves|nelder-mead) pop=();; esac
  dir="$OUT/model-$opt"
  [ -e "$dir/results.json" ] && continue
  rm -rf "$dir"
  python scripts/policy_search.py --model "$MODEL" --optimizer $opt --policy linear \
    --generations 20 "${pop[@]}" "${extra[@]}" --rollouts 4 --horizon 60 --episodes 5 --seed 0 --threads 1 \
    --rerun off --out "$dir" 2> "$dir.log" | tail -1
done
