#!/bin/bash
# Policy-search comparison: linear policy, true simulator; small budgets for a busy 2-core machine.
cd /work/main && source .venv/bin/activate
for task in cartpole-swingup reacher-easy; do
  H=125; [ $task = reacher-easy ] && H=100
  for opt in local hooke-jeeves nelder-mead ga cem es openai-es cmaes; do
    extra=""; pop="--population 16"
    case $opt in cem) extra="--opt min_std=0.05";; hooke-jeeves|nelder-mead) pop="";; esac
    python scripts/policy_search.py --task $task --model sim --optimizer $opt --policy linear \
      --generations 20 $pop $extra --rollouts 4 --horizon $H --episodes 5 --seed 0 --threads 1 \
      --rerun off --out ${OUT:-/tmp/psbench}/sim-$task-$opt 2>/dev/null | tail -1
  done
done
