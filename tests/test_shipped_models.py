"""The six-task grid's shipped models (benchmarks/six-tasks/models/TASK, issue 18): each loads through
run-mpc's ``--model DIR`` on a fresh checkout and plans one decision with the loop's preset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import ROOT, run_script

from data.envs import PLANET_TASKS, default_action_repeat

MODELS = ROOT / "benchmarks" / "six-tasks" / "models"


@pytest.mark.parametrize("task", PLANET_TASKS)
def test_a_shipped_model_loads_and_plans_one_decision(task: str, tmp_path: Path) -> None:
    folder = MODELS / task
    if not (folder / "latest.pt").exists():
        pytest.skip(f"{task}: no model shipped yet (benchmarks/six-tasks/run.sh ships seed 0's when it finishes)")
    assert (folder / "latest.pt").stat().st_size < 4 * 2**20, "weights only: 20 MB for all six at most"
    out = tmp_path / "eval"
    r = run_script("run_mpc", "--model", folder, "--task", task, "--preset", "cpu", "--episodes", 1,
                   "--episode-steps", default_action_repeat(task), "--rerun", "off", "--out", out)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    assert len(results["returns"]) == 1 and results["returns"][0] >= 0.0, results
