"""benchmarks/decision_bench.py: one decision of the loop at a model's own budget, its parts and the FMA peak."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import HANG_S, ROOT

from world_model.learned import ckernels

SCRIPT = ROOT / "benchmarks" / "decision_bench.py"


@pytest.mark.skipif(ckernels.load() is None, reason="no C kernels here: the benchmark's FMA peak needs them")
def test_the_benchmark_times_real_decisions_and_counts_their_flops(tiny_value_model: Path, tmp_path: Path) -> None:
    trained = tiny_value_model
    out = tmp_path / "dec.json"
    cmd = [sys.executable, str(SCRIPT), "--model", str(trained), "--decisions", "3", "--pairs", "2", "--json", str(out)]
    bf16 = bool(ckernels.load().rssm_has_bf16())
    cmd += ["--compare-bf16"] if bf16 else []
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]
    d = json.loads(out.read_text())
    b = d["budget"]
    assert (b["horizon"], b["population"], b["iterations"], b["value"]) == (6, 20, 2, True), "the tiny preset's budget"
    assert d["task"] == "cartpole-swingup" and d["pairs"] == 2
    assert d["flops_per_decision"] == 2 * 20 * (6 * d["flops_per_transition"] + d["value_flops_per_state"])
    assert d["value_flops_per_state"] > 0 and d["imagination_ms_per_decision"] < d["ms_per_decision"]
    assert 0 < d["fraction_of_fma_peak"] < d["imagination_fraction_of_fma_peak"] < 1, "its parts are a lower bound"
    assert d["command"].startswith("python benchmarks/decision_bench.py --model")
    if bf16:
        assert d["budget"]["bf16"] is False and 0 < d["bf16"]["decision_time_ratio"]["median"] < 10
        assert d["bf16"]["imagination_time_ratio"]["pairs"] == 2
    bad = subprocess.run([*cmd[:2], "--model", str(tmp_path / "none"), "--json", str(out)], capture_output=True,
                         text=True, cwd=ROOT, timeout=HANG_S)  # fmt: skip
    assert bad.returncode == 2 and "no such folder" in bad.stderr and "Traceback" not in bad.stderr
    assert bad.stderr.count("\n") == 1
