import json, sys, glob, os
rows = []
for prefix in sys.argv[1:]:
    for opt in ["local","hooke-jeeves","nelder-mead","ga","cem","es","openai-es","cmaes"]:
        f = f"{prefix}-{opt}/results.json"
        if not os.path.exists(f): continue
        d = json.load(open(f)); s = d["search"]; h = d["history"]
        # evaluations to reach 90% of the final best_so_far
        target = 0.9 * h[-1]["best_so_far"] if h[-1]["best_so_far"] > 0 else h[-1]["best_so_far"]
        reach = next(r["evaluations"] for r in h if r["best_so_far"] >= target)
        rows.append((d["task"], d["model"] if d["model"]=="sim" else "learned", opt, d["settings"]["dim"], s["evaluations"], reach, f'{s["estimate"]:.1f}', f'{d["mean"]:.1f} ± {d["stderr"]:.1f}', f'{s["seconds"]:.0f}'))
print("| task | model | optimizer | dim θ | evaluations | evals to 90% of best Û | Û (γ=0.99, m=4) | real return (5 ep) | search s |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows: print("| " + " | ".join(map(str, r)) + " |")
