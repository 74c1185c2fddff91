"""scripts/race.py end to end on tiny settings, and its budget bookkeeping."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest
import torch
from conftest import HANG_S
from warm_python import run_python

import planner

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "race.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return run_python([SCRIPT, *args], timeout=HANG_S, cwd=ROOT)


@pytest.fixture(scope="module")
def race_module():  # noqa: ANN201
    """The race's library (scripts/race.py runs it)."""
    from world_model.toy import race

    return race


def test_race_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "race"
    p = run("--terrain", "traps", "--seeds", "2", "--budget", "60", "--out", str(out))
    assert p.returncode == 0, p.stderr
    lines = [line for line in p.stdout.splitlines() if line.startswith("| ")]
    assert lines[0].startswith("| optimizer | success | reached | median evals to basin | mean final return |")
    assert {line.split(" | ")[0][2:] for line in lines[1:]} == set(planner.OPTIMIZERS)
    result = json.loads((out / "results.json").read_text())
    assert result["mode"] == "terrains" and result["budget"] == 60
    (traps,) = result["terrains"]
    assert traps["terrain"] == "traps" and len(traps["runs"]) == 2 * len(planner.OPTIMIZERS)
    for r in traps["runs"]:
        assert 0 < r["evaluations"] <= 60
        assert r["first_hit"] is None or 1 <= r["first_hit"] <= r["evaluations"]
        assert r["success"] == (r["final_distance"] <= traps["radius"])
    # The same OUT again is refused, one line, exit 2.
    again = run("--terrain", "traps", "--seeds", "1", "--budget", "10", "--out", str(out))
    assert again.returncode == 2 and "already holds a run" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--terrain", "moon"], "--terrain 'moon' is not one of: bowl, traps, rugged, all"),
        (["--seeds", "0"], "expected a positive integer, got 0"),
        (["--optimizers", "cem,sgd"], "unknown sgd"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args: list[str], text: str) -> None:
    p = run(*args)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1 and text in p.stderr, p.stderr


def test_lqr_mode(tmp_path: Path) -> None:
    p = run("--lqr", "--seeds", "1", "--budget", "400", "--optimizers", "cem,hooke-jeeves", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    assert "| optimizer | reached | median evals to 5% | median final gap |" in p.stdout
    result = json.loads((tmp_path / "results.json").read_text())
    assert result["mode"] == "lqr" and [s["optimizer"] for s in result["summary"]] == ["cem", "hooke-jeeves"]
    for r in result["runs"]:
        assert r["gap"] >= -1e-9  # nothing beats the Riccati optimum
        assert (r["first_hit"] is not None) == (r["gap"] <= 0.05)


def test_run_budget_counts_the_first_hit_of_the_best_so_far(race_module) -> None:  # noqa: ANN001
    """A scripted optimizer: the best-so-far first lands in the target at the 5th evaluation."""

    class Scripted(planner.Optimizer):
        name = "scripted"
        defaults = {}
        batches = [torch.tensor([[0.0], [1.0], [0.5]]), torch.tensor([[0.2], [3.0], [2.0]]), torch.tensor([[9.0]] * 3)]

        def _reset(self) -> None:
            self.i = 0

        def _ask(self) -> torch.Tensor:
            return self.batches[min(self.i, 2)]

        def _tell(self, candidates: torch.Tensor, returns: torch.Tensor) -> None:
            self.i += 1

        def _solution(self) -> torch.Tensor:
            return self.batches[0][0]

        def _shift(self, steps: int) -> None:
            pass

        def _state(self) -> dict:
            return {}

    opt = Scripted((1,), low=-10, high=10)
    seen = []
    # Return = x; target: x ≥ 2.5. Batch 2 holds 3.0 at its 2nd row: evaluation 3 + 2 = 5.
    out = race_module.run_budget(opt, lambda c: c[:, 0], 8, lambda c, r: r >= 2.5, lambda i, c, r: seen.append(i))
    assert out["evaluations"] == 6 and out["iterations"] == 2 and seen == [0, 1]  # the 3rd batch would overrun 8
    assert out["first_hit"] == 5 and out["best_return"] == 3.0
    out = race_module.run_budget(Scripted((1,), low=-10, high=10), lambda c: c[:, 0], 8, lambda c, r: r >= 5.0)
    assert out["first_hit"] is None and math.isfinite(out["best_return"])


def test_race_callback_sees_every_told_batch(race_module) -> None:  # noqa: ANN001
    from world_model.toy.terrains import TERRAINS

    calls = []
    result = race_module.race(TERRAINS["bowl"], ["cem", "nelder-mead"], seeds=2, budget=120,
                              callback=lambda *a: calls.append(a))
    for name in ("cem", "nelder-mead"):
        for seed in (0, 1):
            mine = [c for c in calls if c[1] == name and c[2] == seed]
            (run,) = [r for r in result["runs"] if r["optimizer"] == name and r["seed"] == seed]
            assert [c[3] for c in mine] == list(range(run["iterations"]))
            assert sum(c[4].shape[0] for c in mine) == run["evaluations"]
            assert all(c[0] == "bowl" and c[5].shape == c[4].shape[:1] and isinstance(c[6], dict) for c in mine)
