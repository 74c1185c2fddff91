"""Markdown table of policy-search runs: table.py PREFIX... (reads PREFIX-OPT/results.json, or PREFIX-OPT.json as
committed in benchmarks/policy_search/results/: table.py benchmarks/policy_search/results/sim-cartpole-swingup ...)."""

import json
import os
import sys

OPTIMIZERS = ["local", "hooke-jeeves", "nelder-mead", "ga", "cem", "es", "openai-es", "cmaes"]

print("| task | model | optimizer | dim θ | evaluations | evals to 90% of best Û | Û (γ=0.99, m=4) "
      "| real return (5 ep) | search s |")
print("|---|---|---|---|---|---|---|---|---|")
for prefix in sys.argv[1:]:
    for opt in OPTIMIZERS:
        path = next((p for p in (f"{prefix}-{opt}/results.json", f"{prefix}-{opt}.json") if os.path.exists(p)), None)
        if path is None:
            continue
        with open(path) as f:
            d = json.load(f)
        search, history = d["search"], d["history"]
        best = history[-1]["best_so_far"]
        target = 0.9 * best if best > 0 else best  # evaluations to reach 90% of the final best-so-far
        reach = next(r["evaluations"] for r in history if r["best_so_far"] >= target)
        model = "sim" if d["model"] == "sim" else "learned"
        row = (d["task"], model, opt, d["settings"]["dim"], search["evaluations"], reach, f"{search['estimate']:.1f}",
               f"{d['mean']:.1f} ± {d['stderr']:.1f}", f"{search['seconds']:.0f}")
        print("| " + " | ".join(map(str, row)) + " |")
