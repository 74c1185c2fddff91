"""benchmarks/six-tasks/compare_attempts.py over the committed attempt folders: the report's table."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import HANG_S, ROOT

TOOL = ROOT / "benchmarks" / "six-tasks" / "compare_attempts.py"
ATTEMPT_2 = ROOT / "benchmarks" / "six-tasks" / "attempt-2"


def test_compare_matches_each_attempts_own_summary(tmp_path):
    """A complete attempt's per-task finals and six-task mean are its summary.json's; the curve signals are means
    of the rows past --from-steps; an attempt with runs missing names them and gets no six-task mean."""
    partial = tmp_path / "attempt-x"
    (partial / "runs" / "finger-spin").mkdir(parents=True)
    for seed in ("s0", "s2"):
        src = ATTEMPT_2 / "runs" / "finger-spin" / seed
        dst = partial / "runs" / "finger-spin" / seed
        dst.mkdir()
        for name in ("curve.csv", "results.json"):
            (dst / name).write_bytes((src / name).read_bytes())
    out = tmp_path / "out" / "cmp.json"
    r = subprocess.run([sys.executable, str(TOOL), str(ATTEMPT_2), str(partial), "--from-steps", "90000",
                        "--json", str(out), "--md", str(tmp_path / "out" / "cmp.md")],
                       capture_output=True, text=True, timeout=HANG_S, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(out.read_text())["attempts"]
    summary = json.loads((ATTEMPT_2 / "summary.json").read_text())
    for row in summary["rows"]:
        task = got["attempt-2"]["tasks"][row["task"]]
        assert task["final"] == pytest.approx(row["final"]) and task["eval_100k"] == pytest.approx(row["eval_100k"])
    assert got["attempt-2"]["missing"] == []
    assert got["attempt-2"]["six_task_mean_final"] == pytest.approx(summary["six_task_mean_final"])
    finger = got["attempt-x"]["tasks"]["finger-spin"]
    assert set(finger["seeds"]) == {"0", "2"} and finger["final"] == pytest.approx(
        sum(got["attempt-2"]["tasks"]["finger-spin"]["seeds"][s]["final"] for s in ("0", "2")) / 2
    )
    with open(partial / "runs" / "finger-spin" / "s0" / "curve.csv") as f:
        rows = [line.split(",") for line in f.read().splitlines()[1:]]
    past = [float(x[5]) for x in rows if int(x[0]) > 90000 and x[5]]
    assert finger["seeds"]["0"]["openloop_mse"] == pytest.approx(sum(past) / len(past))
    assert "finger-spin/s1" in got["attempt-x"]["missing"] and got["attempt-x"]["six_task_mean_final"] is None
    assert "| finger-spin |" in (tmp_path / "out" / "cmp.md").read_text()


def test_compare_rejects_a_folder_that_is_not_an_attempt(tmp_path):
    out = tmp_path / "cmp.json"
    r = subprocess.run([sys.executable, str(TOOL), str(tmp_path), "--json", str(out)],
                       capture_output=True, text=True, timeout=HANG_S, cwd=ROOT)  # fmt: skip
    assert r.returncode == 2 and "holds no runs/ folder" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()
