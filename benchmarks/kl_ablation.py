"""The KL-term ablation of BENCHMARKS.md, end to end from a clean checkout.

    python benchmarks/kl_ablation.py --runs ~/runs/kl-ablation --out benchmarks/kl-ablation/results.json

1. Data: one online-loop run on cartpole-swingup (``train_agent.py``, the KL settings pinned so that
   later preset changes cannot change the dataset), whose ``data/`` folder every row trains on.
2. For each row and seed: ``train_model.py`` on that dataset (its last 10 % of episodes held out),
   then ``run_mpc.py`` with CEM at the ``cpu`` budget through the model.
3. ``--out``: per row the flags, per seed the final KL, the held-out open-loop reward MSE of the
   last validations and the CEM returns; over the row the mean and standard error of all
   seeds × episodes returns and of the seed means.

Every step leaves its output under ``--runs``; run again, finished steps are skipped and a stopped
training resumes (``--resume``). Each command's stderr goes to ``NAME.log`` beside its output.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from data import atomic

ROOT = Path(__file__).resolve().parents[1]
TASK = "cartpole-swingup"
# The dataset's online loop: the cpu preset's settings as of this ablation, pinned.
DATA_FLAGS = ("--free-nats", "1", "--free-nats-mode", "mean", "--kl-balance", "0.8")
ROWS: dict[str, tuple[str, ...]] = {
    "planet-step": ("--free-nats", "3", "--free-nats-mode", "step", "--kl-balance", "0.5"),
    "planet-mean": ("--free-nats", "3", "--free-nats-mode", "mean", "--kl-balance", "0.5"),
    "free1-mean": ("--free-nats", "1", "--free-nats-mode", "mean", "--kl-balance", "0.5"),
    "free1-bal0.8-mean": ("--free-nats", "1", "--free-nats-mode", "mean", "--kl-balance", "0.8"),
    "free1-bal0.8-step": ("--free-nats", "1", "--free-nats-mode", "step", "--kl-balance", "0.8"),
}
LABELS = {
    "planet-step": "PlaNet: free nats 3 per step, plain KL",
    "planet-mean": "free nats 3 on the mean, plain KL",
    "free1-mean": "free nats 1 on the mean, plain KL",
    "free1-bal0.8-mean": "free nats 1 on the mean, KL balance 0.8",
    "free1-bal0.8-step": "free nats 1 per step, KL balance 0.8",
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=Path, required=True, help="scratch folder for the dataset, models and evaluations")
    p.add_argument("--out", type=Path, required=True, help="the JSON summary to write")
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS), help="rows to run (default all)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default 0 1 2)")
    p.add_argument("--env-steps", type=int, default=30000, help="the dataset's online loop length (default 30000)")
    p.add_argument("--steps", type=int, default=3000, help="updates per model (default 3000)")
    p.add_argument("--episodes", type=int, default=5, help="CEM episodes per model (default 5)")
    p.add_argument("--jobs", type=int, default=1, help="commands run at once, one torch thread each (default 1)")
    return p.parse_args(argv)


def run(cmd: list[str], log: Path) -> None:
    """``cmd`` with its stderr in ``log``; a failure raises with the log's last line."""
    print("+", " ".join(cmd), flush=True)
    with open(log, "w") as err:
        rc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err).returncode
    if rc != 0:
        lines = log.read_text().strip().splitlines() or ["(no stderr)"]
        raise RuntimeError(f"{cmd[1]} exited {rc}: {lines[-1]} (log: {log})")


def script(name: str) -> list[str]:
    return [sys.executable, str(ROOT / "scripts" / name)]


def make_data(runs: Path, env_steps: int) -> Path:
    out = runs / "data-run"
    if not (out / "done").exists():
        resume = ["--resume"] if (out / "latest.pt").exists() else []
        run(script("train_agent.py") + ["--task", TASK, "--env-steps", str(env_steps), "--out", str(out), "--seed", "0",
             "--threads", "1", "--rerun", "off", *DATA_FLAGS, *resume], runs / "data-run.log")  # fmt: skip
        (out / "done").touch()
    return out / "data"


def read_metrics(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def train_and_plan(runs: Path, data: Path, row: str, seed: int, steps: int, episodes: int) -> dict[str, Any]:
    model = runs / f"{row}-s{seed}"
    metrics = model / "metrics.jsonl"
    done = read_metrics(metrics) if metrics.exists() else []
    if not (done and done[-1]["step"] == steps):
        resume = ["--resume"] if (model / "latest.pt").exists() else []
        run(script("train_model.py") + ["--data", str(data), "--out", str(model), "--steps", str(steps),
             "--seed", str(seed), "--threads", "1", "--rerun", "off", *ROWS[row], *resume],
            runs / f"{row}-s{seed}.log")  # fmt: skip
    mpc = runs / f"{row}-s{seed}-cem"
    if not (mpc / "results.json").exists():
        if mpc.exists():  # a stopped evaluation: kept aside, never overwritten
            mpc.rename(tempfile.mkdtemp(dir=runs, prefix=f"{mpc.name}.partial-"))
        run(script("run_mpc.py") + ["--task", TASK, "--model", str(model), "--optimizer", "cem", "--preset", "cpu",
             "--episodes", str(episodes), "--seed", "0", "--threads", "1", "--rerun", "off", "--out", str(mpc)],
            runs / f"{row}-s{seed}-cem.log")  # fmt: skip
    records = read_metrics(metrics)
    result = json.loads((mpc / "results.json").read_text())
    return {
        "seed": seed,
        "final_kl": records[-1]["kl"],
        "val_kl": records[-1]["val_kl"],
        "val_reward_mse_openloop_last3": [r["val_reward_mse_openloop"] for r in records[-3:]],
        "val_reward_mse_const_openloop": records[-1]["val_reward_mse_const_openloop"],
        "returns": result["returns"],
        "ms_per_decision": result.get("ms_per_decision"),
    }


def mean_se(values: list[float]) -> tuple[float, float]:
    n = len(values)
    m = sum(values) / n
    se = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1) / n) if n > 1 else 0.0
    return m, se


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.runs.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MUJOCO_GL", "egl")
    data = make_data(args.runs, args.env_steps)
    jobs = [(row, seed) for row in args.rows for seed in args.seeds]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        done = list(pool.map(lambda j: train_and_plan(args.runs, data, *j, args.steps, args.episodes), jobs))
    rows = {}
    for row in args.rows:
        seeds = [d for (r, _), d in zip(jobs, done, strict=True) if r == row]
        every = [x for d in seeds for x in d["returns"]]
        m, se = mean_se(every)
        sm, sse = mean_se([sum(d["returns"]) / len(d["returns"]) for d in seeds])
        rows[row] = {"label": LABELS[row], "flags": " ".join(ROWS[row]), "seeds": seeds, "mean_return": m,
                     "stderr_return": se, "mean_of_seed_means": sm, "stderr_of_seed_means": sse}  # fmt: skip
    summary = {
        "command": "python benchmarks/kl_ablation.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "task": TASK, "data": {"script": "train_agent.py", "env_steps": args.env_steps, "seed": 0,
                               "flags": " ".join(DATA_FLAGS)},
        "updates": args.steps, "episodes_per_model": args.episodes, "planner": "cem --preset cpu", "rows": rows,
    }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(args.out, json.dumps(summary, indent=1) + "\n")
    for r in rows.values():
        print(f"{r['label']:45s} {r['mean_return']:7.1f} ± {r['stderr_return']:5.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
