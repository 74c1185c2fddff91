"""Data collection speed, RSSM training speed and what 5000 updates on 20 random episodes learn.

    python benchmarks/world_model_bench.py --runs ~/runs/wm-bench --out benchmarks/world-model/results.json

1. ``collect_data.py``: 10 random cartpole-swingup episodes, proprio and 64x64 pixels: wall time,
   returns, bytes on disk.
2. Training speed: updates per second of the RSSM at the ``cpu`` and ``planet`` presets, 1 and 2 torch
   threads, on 20 random episodes (the library's ``train_step``, as train_model.py runs it; best of 3
   blocks of ``--speed-steps`` after 3 warm-up updates).
3. ``train_model.py --steps 5000`` at the ``cpu`` preset on those 20 episodes (2 held out): the final
   held-out metrics against the constant baseline, and the open-loop reward error at every validation.

The machine's load average is recorded at the start and the end. ``--runs`` keeps the datasets and the
model; run again, finished parts are reused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from data import atomic

ROOT = Path(__file__).resolve().parents[1]
TASK = "cartpole-swingup"


def script(name: str, *args: Any, log: Path) -> float:
    """Run scripts/NAME.py with ``args`` (stderr to ``log``); its wall time in seconds."""
    t = time.perf_counter()
    with open(log, "w") as err:
        rc = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{name}.py"), *map(str, args)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=err).returncode  # fmt: skip
    if rc:
        raise SystemExit(f"{name} exited {rc}; see {log}")
    return time.perf_counter() - t


def collect(runs: Path, name: str, episodes: int, *extra: str) -> dict[str, Any]:
    out = runs / name
    if (runs / f"{name}.json").exists():
        return json.loads((runs / f"{name}.json").read_text())
    if out.exists():
        raise SystemExit(f"{out} holds a collection cut short; remove it to measure again")
    log = runs / f"{name}.log"
    wall = script("collect_data", "--task", TASK, "--episodes", episodes, "--out", out, *extra, log=log)
    from data.store import EpisodeStore

    store = EpisodeStore.open(out)
    returns = [float(store.load(i)["reward"].sum()) for i in store.indices()]
    result = {"command": f"collect_data.py --task {TASK} --episodes {episodes} {' '.join(extra)}".strip(),
              "wall_s": wall, "episodes": episodes, "mean_return": sum(returns) / len(returns),
              "bytes": sum(p.stat().st_size for p in out.iterdir())}  # fmt: skip
    (runs / f"{name}.json").write_text(json.dumps(result))
    return result


def training_speed(data: Path, preset: str, threads: int, steps: int) -> float:
    """Best updates/s over 3 blocks of ``steps`` updates of a fresh RSSM on ``data``."""
    import torch

    from data.sampler import SequenceSampler
    from data.store import EpisodeStore
    from world_model.learned.rssm import RSSM
    from world_model.learned.training import make_adam, observation_stats, train_step
    from world_model.presets import PRESETS

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model_config, config = PRESETS[preset].model, PRESETS[preset].train
    store = EpisodeStore.open(data)
    spec = store.meta.spec
    model = RSSM.from_config(model_config, spec.obs_kind, spec.obs_shape, spec.action_dim)
    mean, std = observation_stats([store.load(i)["obs"] for i in store.indices()])
    model.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    adam = make_adam(model, config)
    sampler = SequenceSampler(store, config.batch, config.length, seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        train_step(model, adam, sampler.sample(), config, gen)
    best = 0.0
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(steps):
            train_step(model, adam, sampler.sample(), config, gen)
        best = max(best, steps / (time.perf_counter() - t))
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=Path, required=True, help="scratch folder: datasets, the trained model, logs")
    p.add_argument("--out", type=Path, required=True, help="the JSON to write")
    p.add_argument("--speed-steps", type=int, default=20, help="updates per timed block (default 20)")
    p.add_argument("--train-steps", type=int, default=5000, help="updates of the trained model (default 5000)")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    args.runs.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"command": "python benchmarks/world_model_bench.py " + " ".join(argv or sys.argv[1:]),
                              "load_average_start": os.getloadavg()}  # fmt: skip
    result["collect"] = {"proprio": collect(args.runs, "c10", 10), "pixels": collect(args.runs, "c10p", 10, "--pixels")}
    data = args.runs / "c20"
    collect(args.runs, "c20", 20)
    result["training_speed"] = {f"{preset}_{threads}thread": training_speed(data, preset, threads, args.speed_steps)
                                for preset in ("cpu", "planet") for threads in (1, 2)}  # fmt: skip
    model = args.runs / "model"
    metrics = model / "metrics.jsonl"
    records = [json.loads(x) for x in metrics.read_text().splitlines()] if metrics.exists() else []
    wall = None
    if not records or records[-1]["step"] != args.train_steps:
        resume = ["--resume"] if (model / "latest.pt").exists() else []
        wall = script("train_model", "--data", data, "--out", model, "--steps", args.train_steps, "--preset", "cpu",
                      "--seed", 0, "--threads", 1, "--rerun", "off", *resume, log=args.runs / "model.log")
        records = [json.loads(x) for x in metrics.read_text().splitlines()]
    last = records[-1]
    keys = ("val_reward_mse", "val_reward_mse_const", "val_reward_mse_openloop", "val_reward_mse_const_openloop",
            "val_obs_mse", "val_kl")
    result["trained"] = {"command": f"train_model.py --data DATA --out OUT --steps {args.train_steps} --preset cpu "
                                    "--seed 0 --threads 1 --rerun off",
                         "wall_s": wall, "final": {k: last[k] for k in keys},
                         "openloop_by_step": {r["step"]: r["val_reward_mse_openloop"] for r in records}}  # fmt: skip
    result["load_average_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(args.out, json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
