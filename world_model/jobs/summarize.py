"""Aggregate several runs (seeds) into one table: mean ± standard error per task.

    python scripts/summarize.py runs/mpc-* [--out runs/summary]
    python scripts/summarize.py runs/agent-s0 runs/agent-s1 runs/agent-s2 --budgets 25000,50000,100000

Each RUN_DIR holds a run-mpc / policy-search ``results.json`` or an online-loop ``curve.csv``.
results.json runs are grouped by (task, optimizer, model): with several runs the standard error is
over the runs' means (seeds), with one run it is that run's over its episodes. Curves give, per
task and env-step budget, the last evaluation return at or before the budget, mean ± standard error
over runs. Prints Markdown; with ``--out`` also writes summary.md, summary.json and summary.png.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.cli import ArgumentParser, RunError, UsageError, mean_stderr


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run folders (results.json or curve.csv)")
    p.add_argument("--budgets", default="25000,50000,100000", help="env-step budgets for curves (comma separated)")
    p.add_argument("--out", type=Path, default=None, help="folder for summary.md/json/png")
    args = p.parse_args(argv)
    args.budgets = parse_budgets(args.budgets)
    return args


def parse_budgets(text: str) -> list[int]:
    """``--budgets 25000,50000``: positive integers, comma separated; UsageError otherwise."""
    try:
        budgets = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        raise UsageError(f"--budgets: expected comma-separated integers, got {text!r}") from None
    if not budgets or min(budgets) < 1:
        raise UsageError(f"--budgets: expected positive integers, got {budgets}")
    return budgets


def fmt(mean: float, stderr: float | None) -> str:
    return f"{mean:.1f} ± {stderr:.1f}" if stderr is not None else f"{mean:.1f}"


def load_run(path: Path) -> tuple[str, Any]:
    """("results", dict) or ("curve", rows); UsageError naming the folder otherwise."""
    if not path.is_dir():
        raise UsageError(f"{path}: not a run folder")
    if (path / "results.json").exists():
        try:
            results = json.loads((path / "results.json").read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:  # there, but cut short or damaged
            raise RunError(f"{path / 'results.json'}: not a results file, unreadable ({e})") from None
        try:
            if not results["returns"]:
                raise ValueError("no episodes")
            return "results", results
        except (ValueError, KeyError, TypeError) as e:
            raise UsageError(f"{path / 'results.json'}: not a results file ({e})") from None
    if (path / "curve.csv").exists():
        with open(path / "curve.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows or "eval_return" not in rows[0]:
            raise UsageError(f"{path / 'curve.csv'}: not an online-loop curve")
        return "curve", rows
    raise UsageError(f"{path}: holds neither results.json nor curve.csv")


def summarize_results(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in runs:
        groups[(r["task"], r["optimizer"], "sim" if r["model"] == "sim" else "model")].append(r)
    table = []
    for (task, optimizer, model), rs in sorted(groups.items()):
        if len(rs) > 1:
            mean, se = mean_stderr([float(r["mean"]) for r in rs])
        else:
            mean, se = mean_stderr([float(x) for x in rs[0]["returns"]])
        table.append({"task": task, "optimizer": optimizer, "model": model, "runs": len(rs),
                      "episodes": sum(len(r["returns"]) for r in rs), "mean": mean, "stderr": se,
                      "ms_per_decision": sum(float(r["ms_per_decision"]) for r in rs) / len(rs)})
    return table


def curve_points(rows: list[dict[str, str]]) -> list[tuple[int, float]]:
    return [(int(r["env_steps"]), float(r["eval_return"])) for r in rows if r.get("eval_return") not in (None, "")]


def summarize_curves(curves: list[tuple[str, list[dict[str, str]]]], budgets: list[int]) -> list[dict[str, Any]]:
    table = []
    by_task: dict[str, list[list[tuple[int, float]]]] = defaultdict(list)
    for task, rows in curves:
        by_task[task].append(curve_points(rows))
    for task, runs in sorted(by_task.items()):
        for b in budgets:
            values = [pts_at[-1][1] for pts in runs if (pts_at := [p for p in pts if p[0] <= b]) and
                      max(p[0] for p in pts) >= b]
            if values:
                mean, se = mean_stderr(values)
                table.append({"task": task, "env_steps": b, "runs": len(values), "mean": mean, "stderr": se})
    return table


def markdown(results: list[dict[str, Any]], curves: list[dict[str, Any]]) -> str:
    lines = []
    if results:
        lines += ["| task | optimizer | model | runs | episodes | return (mean ± s.e.) | ms/decision |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['task']} | {r['optimizer']} | {r['model']} | {r['runs']} | {r['episodes']} | "
                  f"{fmt(r['mean'], r['stderr'])} | {r['ms_per_decision']:.0f} |" for r in results]
    if curves:
        lines += ["" if lines else None, "| task | env steps | runs | eval return (mean ± s.e.) |", "|---|---|---|---|"]
        lines = [x for x in lines if x is not None]
        lines += [f"| {r['task']} | {r['env_steps']} | {r['runs']} | {fmt(r['mean'], r['stderr'])} |" for r in curves]
    return "\n".join(lines)


def plot(path: Path, results: list[dict[str, Any]], curves: list[tuple[str, list[dict[str, str]]]],
         names: list[str]) -> None:
    """Eval-return curves (one line per run, labelled ``task: run folder``), or one bar per results group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if curves:
        for (task, rows), name in zip(curves, names, strict=True):
            pts = curve_points(rows)
            if pts:
                ax.plot(*zip(*pts, strict=True), "o-", ms=3, alpha=0.8, label=f"{task}: {name}")
        ax.set_xlabel("env steps")
        ax.set_ylabel("eval return")
    else:
        labels = [f"{r['task']}\n{r['optimizer']} ({r['model']})" for r in results]
        ax.bar(range(len(results)), [r["mean"] for r in results], yerr=[r["stderr"] or 0 for r in results])
        ax.set_xticks(range(len(results)), labels, rotation=45, ha="right", fontsize=7)
        ax.set_ylabel("return")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=7)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    plt.close(fig)
    _cli.atomic_write_bytes(path, png.getvalue())  # a kill leaves the old figure or the new, never half of one


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _cli.check_out(args.out)
    loaded = [load_run(p) for p in args.runs]
    out = _cli.prepare_out(args.out) if args.out is not None else None
    results = summarize_results([x for kind, x in loaded if kind == "results"])
    curve_runs, names = [], []
    for path, (kind, rows) in zip(args.runs, loaded, strict=True):
        if kind == "curve":
            names.append(path.resolve().name)
            meta = path / "data" / "meta.json"
            task = json.loads(meta.read_text())["task"] if meta.exists() else path.name
            curve_runs.append((task, rows))
    curves = summarize_curves(curve_runs, args.budgets)
    text = markdown(results, curves)
    print(text)
    if out is not None:
        _cli.atomic_write_text(out / "summary.md", text + "\n")
        _cli.atomic_write_json(out / "summary.json", {"results": results, "curves": curves})
        plot(out / "summary.png", results, curve_runs, names)
    return 0

