"""Compare complete attempts at issue 18's grid, task by task, from their committed run files (the report's table).

    python benchmarks/six-tasks/compare_attempts.py benchmarks/six-tasks/attempt-2 benchmarks/six-tasks/attempt-4 \\
        --from-steps 60000 --json OUT.json --md OUT.md

Reads each ATTEMPT's ``runs/TASK/sSEED/curve.csv`` and ``results.json`` (what ``summarize_six.py`` commits) and gives,
per attempt, task and seed: the final model's mean return (10 episodes), the loop's evaluation at 100k, and two of
item 3's signals over the rows past ``--from-steps``: the mean training-episode return (the noisy policy that
collected the data) and the mean held-out open-loop reward MSE (the model's error). Each is then averaged over
seeds (mean ± standard error). A seed missing from an attempt is left out of its means and named in the output;
the six-task mean is given for complete attempts only.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from data import atomic
from data.envs import PLANET_TASKS as TASKS
from world_model.bench.tables import fmt, mean_se

SEEDS = (0, 1, 2)
FIELDS = ("final", "eval_100k", "train_return", "openloop_mse")


def column_mean(rows: list[dict[str, str]], name: str, from_steps: int) -> float | None:
    values = [float(r[name]) for r in rows if int(r["env_steps"]) > from_steps and r.get(name)]
    return sum(values) / len(values) if values else None


def run_stats(run: Path, from_steps: int) -> dict[str, float | None]:
    with open(run / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    evals = [float(r["eval_return"]) for r in rows if r.get("eval_return")]
    return {"final": float(json.loads((run / "results.json").read_text())["mean"]),
            "eval_100k": evals[-1] if evals else None,
            "train_return": column_mean(rows, "train_return", from_steps),
            "openloop_mse": column_mean(rows, "val_reward_mse_openloop", from_steps)}  # fmt: skip


def compare(attempts: list[Path], from_steps: int) -> dict:
    out: dict = {"from_steps": from_steps, "attempts": {}}
    for attempt in attempts:
        tasks, missing = {}, []
        for task in TASKS:
            seeds = {}
            for seed in SEEDS:
                run = attempt / "runs" / task / f"s{seed}"
                if (run / "curve.csv").exists() and (run / "results.json").exists():
                    seeds[seed] = run_stats(run, from_steps)
                else:
                    missing.append(f"{task}/s{seed}")
            means = {}
            for field in FIELDS:
                m, se = mean_se([s[field] for s in seeds.values() if s[field] is not None])
                means[field], means[f"{field}_se"] = m, se
            tasks[task] = {"seeds": seeds, **means}
        six = None if missing else sum(t["final"] for t in tasks.values()) / len(TASKS)  # complete attempts only
        out["attempts"][attempt.name] = {"tasks": tasks, "missing": missing, "six_task_mean_final": six}
    return out


def markdown(result: dict) -> str:
    names = list(result["attempts"])
    head = ["task", *(f"{n}: {label}" for label in ("final", "100k", "train", "MSE") for n in names)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in TASKS:
        cells = [task]
        for field, digits in (("final", 1), ("eval_100k", 1), ("train_return", 0), ("openloop_mse", 3)):
            for n in names:
                t = result["attempts"][n]["tasks"][task]
                cells.append(fmt(t[field], t[f"{field}_se"], digits))
        lines.append("| " + " | ".join(cells) + " |")
    six = [result["attempts"][n]["six_task_mean_final"] for n in names]
    cells = ["six-task mean", *("—" if v is None else f"{v:.1f}" for v in six), *[""] * (len(head) - 1 - len(names))]
    lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("attempts", type=Path, nargs="+", help="attempt folders (benchmarks/six-tasks/attempt-N)")
    p.add_argument("--from-steps", type=int, default=60000, help="curve rows past this many env steps (default 60000)")
    p.add_argument("--json", type=Path, required=True, help="where the figures go")
    p.add_argument("--md", type=Path, default=None, help="where the markdown table goes")
    args = p.parse_args()
    for attempt in args.attempts:
        if not (attempt / "runs").is_dir():
            print(f"compare_attempts.py: error: {attempt} holds no runs/ folder (expected an attempt folder "
                  "written by summarize_six.py)", file=sys.stderr)  # fmt: skip
            return 2
    if args.from_steps < 0:
        print(f"compare_attempts.py: error: --from-steps {args.from_steps}: expected 0 or more", file=sys.stderr)
        return 2
    result = compare(args.attempts, args.from_steps)
    for path in (args.json, args.md):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(args.json, result)
    if args.md is not None:
        atomic.write_text(args.md, markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
