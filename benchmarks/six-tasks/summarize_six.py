"""Collect one attempt at issue 18's grid (benchmarks/six-tasks/attempt-N/): curves, results, videos, weights, figure.

    python benchmarks/six-tasks/summarize_six.py --runs RUNS --out benchmarks/six-tasks/attempt-N [--models DIR] \\
        [--title T] [--tasks T ...] [--seeds S ...]

RUNS is the folder ``run.sh`` filled: ``RUNS/train/TASK/cem/sSEED`` (the online loop, sweep layout) and
``RUNS/eval/TASK/cem/sSEED`` (run-mpc on the final model, 10 episodes, with ``video.gif``). Writes, under OUT:

    runs/TASK/sSEED/curve.csv, results.json, attempt.json,  each finished run's small outputs (profile.json: its
        profile.json                                        seconds per phase, world_model.online's)
    videos/TASK.gif                                         seed 0's evaluation video
    models/TASK/latest.pt                                   seed 0's final model, weights only (--models: elsewhere)
    summary.json, summary.md, curves.png                    the table and the six-panel figure
    README.md                                               which runs are done and which remain

``--tasks`` (default PlaNet's six) may name any task of the reference table below (issue 36's six further tasks
among them), ``--seeds`` the seeds (default 0 1 2). Runs that have not finished are listed as remaining and left out
of every mean. A run missing from RUNS
whose outputs OUT already holds (an earlier machine's RUNS, lost with it) counts from those committed files.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from data.envs import PLANET_TASKS
from world_model.bench.tables import fmt, mean_se
from world_model.presets import DEFAULT_PRESET

SEEDS = (0, 1, 2)
#: DreamerV3 with proprio inputs at 100k env steps (danijar/dreamerv3 scores/dmc_proprio-dreamerv3.json.gz at e3f0224,
#: 5 seeds, the x = 100000 bin): issue 18's targets. The PlaNet six are rounded as issue 18 gave them.
DREAMERV3 = {"cartpole-swingup": 528, "reacher-easy": 693, "cheetah-run": 283, "finger-spin": 766,
             "ball_in_cup-catch": 730, "walker-walk": 475, "walker-stand": 767.3, "walker-run": 243.2,
             "reacher-hard": 768.0, "finger-turn_easy": 394.8, "cartpole-balance_sparse": 559.0,
             "hopper-stand": 58.7}  # fmt: skip
#: TD-MPC2 with state inputs at 100k env steps (nicklashansen/tdmpc2 results/tdmpc2/TASK.csv at e9f5932, 3 seeds):
#: issue 36's.
TDMPC2 = {"cartpole-swingup": 839.4, "reacher-easy": 936.9, "cheetah-run": 519.1, "finger-spin": 947.5,
          "ball_in_cup-catch": 981.2, "walker-walk": 961.9, "walker-stand": 981.2, "walker-run": 723.0,
          "reacher-hard": 414.2, "finger-turn_easy": 488.0, "cartpole-balance_sparse": 1000.0,
          "hopper-stand": 28.2}  # fmt: skip
MEAN_TARGET = 650.0


def read_curve(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, required=True, help="the folder run.sh filled")
    p.add_argument("--out", type=Path, required=True, help="where the summary goes (benchmarks/six-tasks/attempt-N)")
    p.add_argument("--models", type=Path, default=None, help="where seed 0's weights go (default OUT/models)")
    p.add_argument("--title", default="the six PlaNet tasks with the learned model", help="the README's heading")
    p.add_argument("--tasks", nargs="+", default=list(PLANET_TASKS), choices=list(DREAMERV3), metavar="TASK",
                   help="the grid's tasks (default PlaNet's six)")
    p.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS), help="the grid's seeds (default 0 1 2)")
    args = p.parse_args()
    tasks, seeds, planet = tuple(args.tasks), tuple(args.seeds), tuple(args.tasks) == PLANET_TASKS
    models = args.models or args.out / "models"
    from data import atomic
    from world_model.learned.checkpoint import export_weights
    from world_model.sweep import SWEEP_FILE

    earlier_file = args.out / "summary.json"  # a new RUNS (a new machine) has no sweep.json until its sweep starts
    earlier = json.loads(earlier_file.read_text()) if earlier_file.exists() else {}

    def grid_flags(job: str, key: str) -> list[str]:
        sweep_file = args.runs / job / SWEEP_FILE
        return json.loads(sweep_file.read_text()).get("flags", []) if sweep_file.exists() else earlier.get(key, [])

    flags, eval_flags = grid_flags("train", "train_flags"), grid_flags("eval", "eval_flags")

    rows, status = [], []
    curves: dict[str, list[list[tuple[int, float]]]] = {}
    for task in tasks:
        evals_100k, finals, points = [], [], []
        for seed in seeds:
            train = args.runs / "train" / task / "cem" / f"s{seed}"
            ev = args.runs / "eval" / task / "cem" / f"s{seed}"
            done_train, done_eval = (train / "complete.json").exists(), (ev / "complete.json").exists()
            target = args.out / "runs" / task / f"s{seed}"  # where this run's small outputs are committed
            if not done_train and (target / "curve.csv").exists():  # committed by an earlier machine's summary
                train, done_train = target, True
                if not done_eval and (target / "results.json").exists():
                    ev, done_eval = target, True
            attempt = json.loads((train / "attempt.json").read_text()) if (train / "attempt.json").exists() else {}
            entry = {"task": task, "seed": seed, "trained": done_train, "evaluated": done_eval}
            if (train / "curve.csv").exists():
                curve = read_curve(train / "curve.csv")
                entry["env_steps"] = int(curve[-1]["env_steps"]) if curve else 0
                entry["wall_s"] = float(curve[-1]["wall_s"]) if curve else None
            entry["load"] = [attempt.get("load_at_start"), attempt.get("load_at_end")]
            status.append(entry)
            if not done_train:
                continue
            target.mkdir(parents=True, exist_ok=True)
            for name in ("curve.csv", "attempt.json", "profile.json"):  # attempt.json: the sweep's record (wall time,
                # load); profile.json: the loop's seconds per phase (issue 36 item 4: the cost of the evidence)
                if (train / name).exists() and train != target:
                    atomic.write_bytes(target / name, (train / name).read_bytes())
            pts = [(int(r["env_steps"]), float(r["eval_return"])) for r in curve if r.get("eval_return")]
            points.append(pts)
            evals_100k.append(pts[-1][1])
            if seed == seeds[0] and train != target:  # a committed run's weights are already shipped
                export_weights(train, models / task)
            if done_eval:
                if ev != target:
                    atomic.write_bytes(target / "results.json", (ev / "results.json").read_bytes())
                finals.append(float(json.loads((ev / "results.json").read_text())["mean"]))
                if seed == seeds[0] and (ev / "video.gif").exists():
                    (args.out / "videos").mkdir(parents=True, exist_ok=True)
                    atomic.write_bytes(args.out / "videos" / f"{task}.gif", (ev / "video.gif").read_bytes())
        curves[task] = points
        e_m, e_se = mean_se(evals_100k)
        f_m, f_se = mean_se(finals)
        rows.append({"task": task, "dreamerv3": DREAMERV3[task], "tdmpc2": TDMPC2[task],
                     "seeds_trained": len(evals_100k), "seeds_evaluated": len(finals), "eval_100k": e_m,
                     "eval_100k_se": e_se, "final": f_m, "final_se": f_se,
                     "meets": None if e_m is None or f_m is None or len(finals) < len(seeds) else
                     bool(e_m >= DREAMERV3[task] and f_m >= DREAMERV3[task]),
                     "meets_tdmpc2": None if f_m is None or len(finals) < len(seeds) else
                     bool(f_m >= TDMPC2[task])})  # fmt: skip
    complete = [r for r in rows if r["seeds_evaluated"] == len(seeds)]
    mean = sum(r["final"] for r in complete) / len(complete) if len(complete) == len(tasks) else None
    summary = {"rows": rows, "tasks": list(tasks), "seeds": list(seeds),
               "six_task_mean_final": mean if planet else None, "task_mean_final": mean,
               "mean_target": MEAN_TARGET if planet else None, "train_flags": flags, "eval_flags": eval_flags,
               "runs": status}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(args.out / "summary.json", json.dumps(summary, indent=2) + "\n")

    yes_no = lambda v: "—" if v is None else ("yes" if v else "no")  # noqa: E731
    lines = ["| task | DreamerV3 (100k) | TD-MPC2 (100k) | loop's eval at 100k | final model, 10 episodes | seeds | "
             "meets DreamerV3 | meets TD-MPC2 |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['task']} | {r['dreamerv3']} | {r['tdmpc2']} | {fmt(r['eval_100k'], r['eval_100k_se'])} | "
                     f"{fmt(r['final'], r['final_se'])} | {r['seeds_evaluated']}/{len(seeds)} | "
                     f"{yes_no(r['meets'])} | {yes_no(r['meets_tdmpc2'])} |")
    mean_text = "—" if mean is None else f"{mean:.1f}"
    d_mean, t_mean = (sum(table[t] for t in tasks) / len(tasks) for table in (DREAMERV3, TDMPC2))
    lines.append(f"| {'six-task' if planet else 'task'} mean | {d_mean:.1f} | {t_mean:.1f} | | {mean_text} | | "
                 f"{f'target {MEAN_TARGET:.0f}' if planet else ''} | |")
    atomic.write_text(args.out / "summary.md", "\n".join(lines) + "\n")

    state = ["| task | seed | trained (env steps) | evaluated | wall (s) | load avg at start / end |",
             "|---|---|---|---|---|---|"]
    for e in status:
        load = " / ".join("—" if x is None else f"{x[0]:.1f}" for x in e["load"])
        state.append(f"| {e['task']} | {e['seed']} | {'done' if e['trained'] else 'remaining'} "
                     f"({e.get('env_steps', 0)}) | {'done' if e['evaluated'] else 'remaining'} | "
                     f"{e.get('wall_s') or '—'} | {load} |")
    cost = cost_lines(args.out, tasks, seeds)
    shown = [t for t in tasks if (args.out / "videos" / f"{t}.gif").exists()]
    videos = [f"Videos (seed {seeds[0]}'s model, the first of its 10 evaluation episodes): "
              + " · ".join(f"[{t}](videos/{t}.gif)" for t in shown), ""] if shown else []  # fmt: skip
    shown_eval = [f for i, f in enumerate(eval_flags)  # the run's own paths are not part of the command
                  if f not in ("--model", "--video") and (i == 0 or eval_flags[i - 1] not in ("--model", "--video"))]
    readme = [f"# Issue 18: {args.title}", "",
              "Made by `bash benchmarks/six-tasks/run.sh RUNS` (its last step, `summarize_six.py`, writes this "
              "folder). Targets: DreamerV3-proprio's 100k-step scores (issue 18) and TD-MPC2's (issue 36).", "",
              f"Every run: `train_agent.py {' '.join(flags)}` (the grid's flags, `RUNS/train/sweep.json`"
              f"{'' if '--preset' in flags else f'; no --preset: the default, {DEFAULT_PRESET}'}), then "
              f"`run_mpc.py {' '.join(shown_eval) or '--episodes 10'}` on its final model "
              "(the grid's evaluation flags, `RUNS/eval/sweep.json`).", "", *lines, "", *videos, "## Runs", "",
              *state, "", *cost]  # fmt: skip
    atomic.write_text(args.out / "README.md", "\n".join(readme))
    plot(args.out / "curves.png", curves, tasks)
    print("\n".join(lines))
    return 0


PHASES = {"planning": ("train_planning", "eval_planning"), "updates": ("updates", "held_out_check"),
          "env": ("seed_env", "seed_policy", "train_env", "eval_env"), "writing": ("writing",)}


def cost_lines(out: Path, tasks: tuple[str, ...], seeds: tuple[int, ...]) -> list[str]:
    """The README's cost of the evidence: each committed run's wall time and its phases' shares (its profile.json),
    and the grid's wall time from the first run's start to the last one's end (the sweep's attempt.json)."""
    from datetime import datetime

    lines = ["## Cost", "", "| task | seed | wall (s) | planning | updates | env steps | writing |",
             "|---|---|---|---|---|---|---|"]
    spans = []
    for task in tasks:
        for seed in seeds:
            run = out / "runs" / task / f"s{seed}"
            if (run / "attempt.json").exists():
                a = json.loads((run / "attempt.json").read_text())
                if a.get("started") and a.get("ended"):
                    spans.append((datetime.fromisoformat(a["started"]), datetime.fromisoformat(a["ended"])))
            if not (run / "profile.json").exists():
                continue
            prof = json.loads((run / "profile.json").read_text())
            wall = float(prof["wall_s"])
            share = {k: sum(prof["seconds"].get(n, 0.0) for n in names) / wall for k, names in PHASES.items()}
            lines.append(f"| {task} | {seed} | {wall:.0f} | " + " | ".join(f"{share[k]:.0%}" for k in PHASES) + " |")
    if len(lines) == 4:  # no run has a profile (runs from before it was written)
        lines = lines[:1]
    if spans:
        grid = (max(e for _, e in spans) - min(s for s, _ in spans)).total_seconds()
        lines += ["", f"The grid's wall time, first start to last end ({len(spans)} runs): {grid / 3600:.2f} h. It "
                  "spans every session the grid took, the gaps between them included."]  # fmt: skip
    return [*lines, ""] if len(lines) > 1 else []


def plot(path: Path, curves: dict[str, list[list[tuple[int, float]]]], tasks: tuple[str, ...]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = -(-len(tasks) // 3)
    fig, axes = plt.subplots(rows, 3, figsize=(12, 3.25 * rows), dpi=100, sharex=True, squeeze=False)
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    for ax, task in zip(axes.flat, tasks, strict=False):
        runs = curves.get(task, [])
        if runs:
            steps = sorted(set.intersection(*(set(s for s, _ in pts) for pts in runs)))
            values = [[dict(pts)[s] for pts in runs] for s in steps]
            m = [sum(v) / len(v) for v in values]
            se = [mean_se(v)[1] or 0.0 for v in values]
            ax.plot(steps, m, "o-", ms=3, label=f"latent-mpc ({len(runs)} seeds)")
            ax.fill_between(steps, [a - b for a, b in zip(m, se, strict=True)],
                            [a + b for a, b in zip(m, se, strict=True)], alpha=0.25)  # fmt: skip
        ax.axhline(DREAMERV3[task], color="tab:red", ls="--", lw=1, label="DreamerV3 at 100k")
        ax.axhline(TDMPC2[task], color="tab:green", ls=":", lw=1, label="TD-MPC2 at 100k")
        ax.set_title(task, fontsize=10)
        ax.set_ylim(0, 1000)
        ax.set_xlim(0, 100_000)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("env steps")
    for ax in axes[:, 0]:
        ax.set_ylabel("eval return (mean ± s.e.)")
    axes.flat[0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
