#!/usr/bin/env bash
# Issue 18 item 3 for one trained model: is the planner or the model short? Every row plans real episodes
# through MODEL at the cpu budget, changing one thing; then benchmarks/model_diagnosis.py checks the model's
# open-loop reward sums and its value against what really happened.
#
#   bash benchmarks/six-tasks/diagnose.sh MODEL OUT [EPISODES]
#
# OUT/ROW/results.json per row (run_mpc.py), OUT/diagnosis.json, OUT/summary.json (both in one); rows already
# done are skipped.
#   value-on    CEM at the cpu preset's budget, N=100 K=10 I=4 H=12, with the value head when there is one: the
#               loop's own setting for a model trained at --preset cpu; a cpu-value model's loop plans at H=4,
#               so for it the h4 row is the loop's setting and this row is H=12
#   value-off   the imagined rewards alone (models with a value head only)
#   h4          H=4: the value does the work beyond 4 decisions
#   icem-400    iCEM at CEM's 400 evaluations per decision (135 + 108 + 86 + 69)
#   particles-4 4 sampled imaginations per candidate, averaged
set -euo pipefail
MODEL=${1:?usage: diagnose.sh MODEL OUT [EPISODES]}
OUT=${2:?usage: diagnose.sh MODEL OUT [EPISODES]}
EPISODES=${3:-2}
mkdir -p "$OUT"
common=(--model "$MODEL" --preset cpu --episodes "$EPISODES" --threads 1 --rerun off)
row() {
  local name=$1; shift
  [ -f "$OUT/$name/complete.json" ] && return 0
  rm -rf "$OUT/$name"
  python scripts/run_mpc.py "${common[@]}" "$@" --out "$OUT/$name" 2> "$OUT/$name.log" || { tail -n 3 "$OUT/$name.log"; return 1; }
}
row value-on
if python - "$MODEL" <<'EOF'
import sys
from world_model.learned.checkpoint import read_checkpoint
sys.exit(0 if (read_checkpoint(sys.argv[1]).get("model_config") or {}).get("value") else 1)
EOF
then
  row value-off --value off
fi
row h4 --horizon 4
row icem-400 --optimizer icem --population 135
row particles-4 --particles 4
[ -f "$OUT/diagnosis.json" ] || python benchmarks/model_diagnosis.py --model "$MODEL" --episodes "$EPISODES" --json "$OUT/diagnosis.json" 2> "$OUT/diagnosis.log"
python - "$OUT" <<'EOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = {p.parent.name: json.loads(p.read_text()) for p in sorted(out.glob("*/results.json"))}
from data import atomic
table = {k: {"returns": v["returns"], "mean": v["mean"], "stderr": v["stderr"]} for k, v in rows.items()}
summary = {"model": rows["value-on"]["model"], "rows": table,
           "diagnosis": json.loads((out / "diagnosis.json").read_text())["mean"]}
atomic.write_json(out / "summary.json", summary)
print(json.dumps(summary, indent=1))
EOF
