#!/usr/bin/env bash
# Issue 18: how the search budget at H=4 changes what one trained model plans. Each row plans EPISODES real
# episodes through MODEL with CEM at H=4 (the cpu preset's N=100 K=10 I=4 and warm start, then the row's
# flags), the value head on when the model has one.
#
#   bash benchmarks/six-tasks/budget.sh MODEL OUT [EPISODES] [NAME:FLAGS ...]
#
# OUT/NAME/results.json per row (run_mpc.py), OUT/summary.json (returns, mean, stderr, ms per decision of every
# row); rows already done are skipped. Without rows: the loop's N=100 K=10, and N=300 K=10 (the cpu preset's
# imagined transitions per decision at H=12, 4,800, spent at H=4).
set -euo pipefail
MODEL=${1:?usage: budget.sh MODEL OUT [EPISODES] [NAME:FLAGS ...]}
OUT=${2:?usage: budget.sh MODEL OUT [EPISODES] [NAME:FLAGS ...]}
EPISODES=${3:-4}
shift $(( $# < 3 ? $# : 3 ))
[ $# -gt 0 ] || set -- "n100:" "n300-k10:--population 300"
mkdir -p "$OUT"
for spec in "$@"; do
  name=${spec%%:*}; flags=${spec#*:}
  [ -f "$OUT/$name/complete.json" ] && continue
  rm -rf "${OUT:?}/$name"
  # shellcheck disable=SC2086
  python scripts/run_mpc.py --model "$MODEL" --preset cpu --episodes "$EPISODES" --threads 1 --rerun off --horizon 4 \
      $flags --out "$OUT/$name" 2> "$OUT/$name.log" || { tail -n 3 "$OUT/$name.log"; exit 1; }
done
python - "$OUT" <<'EOF'
import json, sys
from pathlib import Path
from data import atomic
out = Path(sys.argv[1])
rows = {p.parent.name: json.loads(p.read_text()) for p in sorted(out.glob("*/results.json"))}
table = {k: {"returns": v["returns"], "mean": v["mean"], "stderr": v["stderr"], "settings": v["settings"],
             "ms_per_decision": round(v["ms_per_decision"], 1)} for k, v in rows.items()}
atomic.write_json(out / "summary.json", {"model": next(iter(rows.values()))["model"], "rows": table})
for k, v in table.items():
    print(f"{k:14s} {v['mean']:7.1f} ± {v['stderr']:5.1f}  {v['ms_per_decision']:6.1f} ms/decision  {v['returns']}")
EOF
