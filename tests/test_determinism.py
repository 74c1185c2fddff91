"""Same seed and settings → bit-identical results on the CPU, for every script, at tiny sizes.

Each test runs a script twice as separate processes — at the same time, so that one run cannot
lean on state the other left behind and the pair costs one run's wall time — and compares what they
wrote: dataset arrays, checkpoint tensors (model, Adam, every RNG state), results.json returns,
curves (all but the wall-clock column), saved policies. Where it is cheap, a run with another seed
must differ; elsewhere the compared results are checked to be non-trivial, so a comparison that
could never fail (say, of two empty files) would be caught.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import HANG_S, ROOT

from data.store import EpisodeStore

CARTPOLE = ["--task", "cartpole-swingup"]


def runs(*commands: tuple[str, list[object]]) -> None:
    """Run ``(script, args)`` commands concurrently; each must succeed."""
    procs = [subprocess.Popen([sys.executable, str(ROOT / "scripts" / f"{name}.py"), *map(str, args)], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name, args in commands]  # fmt: skip
    errors = [p.communicate(timeout=HANG_S)[1] for p in procs]
    for (name, _), p, err in zip(commands, procs, errors, strict=True):
        assert p.returncode == 0, f"{name}: {err[-3000:]}"


def episodes(root: Path) -> list[dict[str, np.ndarray]]:
    store = EpisodeStore.open(root)
    return [store.load(i) for i in store.indices()]


def same_episodes(a: list[dict[str, np.ndarray]], b: list[dict[str, np.ndarray]]) -> bool:
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(a, b, strict=True)
    )


def same_tensors(a: Any, b: Any) -> bool:
    """Nested dicts/lists of tensors and plain values, compared exactly."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_tensors(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def curve(out: Path) -> list[dict[str, str]]:
    with open(out / "curve.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


def results(out: Path) -> dict[str, Any]:
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("determinism")
    args = [*CARTPOLE, "--episodes", 4, "--episode-steps", 160]
    runs(("collect_data", [*args, "--out", root / "a"]), ("collect_data", [*args, "--out", root / "b"]),
         ("collect_data", [*args, "--seed", 1, "--out", root / "other"]))
    return root / "a", root / "b", root / "other"


def test_collect_data_is_deterministic(datasets: tuple[Path, Path, Path]) -> None:
    a, b, other = datasets
    assert same_episodes(episodes(a), episodes(b))
    assert not same_episodes(episodes(a), episodes(other))
    assert (a / "meta.json").read_text() == (b / "meta.json").read_text()


TRAIN = ["--steps", 12, "--eval-every", 6, "--checkpoint-every", 6, "--preset", "tiny", "--val-fraction", 0.25,
         "--val-batches", 1, "--rerun", "off"]


@pytest.fixture(scope="module")
def models(datasets: tuple[Path, Path, Path]) -> tuple[Path, Path, Path]:
    data = datasets[0]
    root = data.parent
    runs(("train_model", ["--data", data, "--out", root / "m1", *TRAIN]),
         ("train_model", ["--data", data, "--out", root / "m2", *TRAIN]))
    return root / "m1", root / "m2"


def test_train_model_is_deterministic(models: tuple[Path, Path]) -> None:
    a, b = (torch.load(m / "latest.pt", weights_only=True) for m in models)
    assert a["step"] == b["step"] == 12
    for key in ("model", "optimizer", "rng", "extra", "spec", "train_config", "model_config", "normalization"):
        assert same_tensors(a[key], b[key]), f"checkpoint {key!r} differs between identical runs"
    assert (models[0] / "metrics.jsonl").read_text() == (models[1] / "metrics.jsonl").read_text()
    assert len(a["optimizer"]["state"]) > 0 and a["optimizer"]["state"][0]["step"] == 12  # it did train


MPC = ["--optimizer", "cem", "--preset", "tiny", "--episodes", 2, "--episode-steps", 32, "--rerun", "off"]


def test_run_mpc_sim_and_model_are_deterministic(models: tuple[Path, Path], tmp_path: Path) -> None:
    sim = [*CARTPOLE, "--model", "sim", *MPC]
    model = ["--model", models[0], *MPC, "--particles", 2]
    runs(("run_mpc", [*sim, "--out", tmp_path / "s1"]), ("run_mpc", [*sim, "--out", tmp_path / "s2"]),
         ("run_mpc", [*model, "--out", tmp_path / "m1"]), ("run_mpc", [*model, "--out", tmp_path / "m2"]))
    for x, y in (("s1", "s2"), ("m1", "m2")):
        rx, ry = results(tmp_path / x), results(tmp_path / y)
        assert len(rx["returns"]) == 2 and rx["returns"] == ry["returns"], (x, rx["returns"], ry["returns"])
        assert rx["returns"][0] != rx["returns"][1]  # two different episodes, really planned
        assert rx["settings"] == ry["settings"] and rx["decisions"] == ry["decisions"] == 8


AGENT = [*CARTPOLE, "--episode-steps", 160, "--seed-episodes", 2, "--updates-per-episode", 4, "--eval-every", 480,
         "--preset", "tiny", "--threads", 1, "--rerun", "off", "--env-steps", 480]


def test_train_agent_is_deterministic(tmp_path: Path) -> None:
    runs(("train_agent", [*AGENT, "--out", tmp_path / "a"]), ("train_agent", [*AGENT, "--out", tmp_path / "b"]))
    a, b = (curve(tmp_path / x) for x in "ab")
    assert len(a) == 3 and a[-1]["eval_return"] != "" and a[-1]["loss"] != "" and a == b, (a, b)
    assert len({row["train_return"] for row in a}) == 3  # three different episodes
    assert same_episodes(episodes(tmp_path / "a" / "data"), episodes(tmp_path / "b" / "data"))
    ka, kb = (torch.load(tmp_path / x / "latest.pt", weights_only=True) for x in "ab")
    assert ka["step"] == kb["step"] == 4 and same_tensors(ka["model"], kb["model"])


def test_policy_search_and_race_are_deterministic(tmp_path: Path) -> None:
    search = [*CARTPOLE, "--model", "sim", "--optimizer", "cem", "--generations", 2, "--population", 6,
              "--elites", 2, "--rollouts", 2, "--horizon", 8, "--episodes", 1, "--episode-steps", 48, "--rerun", "off"]
    race = ["--terrain", "traps", "--seeds", 2, "--budget", 60, "--optimizers", "cem,ga,nelder-mead", "--rerun", "off"]
    runs(("policy_search", [*search, "--out", tmp_path / "p1"]), ("policy_search", [*search, "--out", tmp_path / "p2"]),
         ("race", [*race, "--out", tmp_path / "r1"]), ("race", [*race, "--out", tmp_path / "r2"]))
    p1, p2 = results(tmp_path / "p1"), results(tmp_path / "p2")
    assert p1["returns"] == p2["returns"] and p1["search"]["estimate"] == p2["search"]["estimate"]
    assert [{k: v for k, v in h.items() if k != "seconds"} for h in p1["history"]] == [
        {k: v for k, v in h.items() if k != "seconds"} for h in p2["history"]]
    t1, t2 = (torch.load(tmp_path / p / "policy.pt", weights_only=True) for p in ("p1", "p2"))
    assert same_tensors(t1, t2)
    r1, r2 = results(tmp_path / "r1"), results(tmp_path / "r2")
    assert r1["terrains"] == r2["terrains"]
    assert len({json.dumps(r["solution"]) for r in r1["terrains"][0]["runs"]}) > 1  # not all the same point
