#!/bin/bash
# The same families searching a linear policy inside the learned cartpole model (imagined rollouts).
cd /work/main && source .venv/bin/activate
M=/tmp/psbench/model-snapshot   # a frozen copy of /work/runs/agent-cartpole-s0 (its latest.pt and data/)
for opt in local hooke-jeeves nelder-mead ga cem es openai-es cmaes; do
  extra=""; pop="--population 16"
  case $opt in cem) extra="--opt min_std=0.05";; hooke-jeeves|nelder-mead) pop="";; esac
  python scripts/policy_search.py --model $M --optimizer $opt --policy linear \
    --generations 20 $pop $extra --rollouts 4 --horizon 60 --episodes 5 --seed 0 --threads 1 \
    --rerun off --out /tmp/psbench/model-$opt 2>/dev/null | tail -1
done
