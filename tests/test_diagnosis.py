"""world_model.learned.diagnosis and benchmarks/model_diagnosis.py: open-loop reward sums, the value's calibration."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import HANG_S, ROOT

from world_model.learned import diagnosis
from world_model.learned.rssm import RSSM, RSSMConfig

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value=True)


def episode(T: int = 30) -> diagnosis.Episode:
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(T, 1, generator=g) * 2 - 1
    actions[0] = 0
    return diagnosis.Episode(torch.randn(T, 5, generator=g), actions, torch.rand(T, generator=g))


def model() -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(SMALL, "proprio", (5,), 1)


def test_open_loop_sums_compare_imagined_and_real_rewards_window_by_window() -> None:
    ep, m, H = episode(), model(), 4
    predicted, true = diagnosis.open_loop_sums(m, ep, H)
    assert predicted.shape == true.shape == (30 - H,)
    assert torch.allclose(true[3], ep.rewards[4 : 4 + H].sum())
    # window t is imagined from belief t along the actions executed after it
    belief = diagnosis.beliefs(m, ep).index(slice(3, 4))
    with torch.no_grad():
        want = m.reward(m.imagine(belief, ep.actions[None, 4 : 4 + H], sample=False)).sum()
    assert torch.allclose(predicted[3], want, atol=1e-5)
    sampled, _ = diagnosis.open_loop_sums(m, ep, H, particles=3, seed=1)
    assert not torch.allclose(sampled, predicted)
    with torch.no_grad():  # a reward head that predicts 0: bias 0
        last = m.reward_head[-1]
        last.weight.zero_(), last.bias.zero_()
    s = diagnosis.open_loop_summary(*diagnosis.open_loop_sums(m, ep, H))
    assert s["bias"] == 0.0 and s["predicted_mean"] == 0.0 and s["true_mean"] > 0


def test_value_calibration_uses_the_discounted_return_that_followed() -> None:
    ep, m = episode(), model()
    out = diagnosis.value_calibration(m, ep, discount=0.5, tail=10)
    r = ep.rewards.double()
    after = [sum(0.5**k * float(r[t + 1 + k]) for k in range(30 - t - 1)) for t in range(20)]
    assert out["return_mean"] == pytest.approx(sum(after) / 20, rel=1e-9)
    with pytest.raises(AssertionError, match="tail must be"):
        diagnosis.value_calibration(m, ep, discount=0.5, tail=29)


def test_the_benchmark_plans_real_episodes_and_writes_its_json(tiny_value_model: Path, tmp_path: Path) -> None:
    trained = tiny_value_model
    out = tmp_path / "diag.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "model_diagnosis.py"), "--model", str(trained), "--episodes", "1",
           "--particles", "2", "--json", str(out)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]
    d = json.loads(out.read_text())
    assert (d["preset"], d["horizon"]) == ("tiny", 6), "no planner flags: the model's own preset and horizon"
    assert d["task"] == "cartpole-swingup" and len(d["episodes"]) == 1 and d["value_head"] is True
    assert d["episodes"][0]["decisions"] == 125 and d["tail"] == 62
    assert {"open_loop_sampled.bias", "value.corr", "return"} <= set(d["mean"])
    bad = subprocess.run([*cmd[:2], "--model", str(tmp_path / "none"), "--json", str(out)], capture_output=True,
                         text=True, cwd=ROOT, timeout=HANG_S)  # fmt: skip
    assert bad.returncode == 2 and "no such folder" in bad.stderr and "Traceback" not in bad.stderr


def test_a_model_without_value_head_gets_no_value_check() -> None:
    m = RSSM.from_config(dataclasses.replace(SMALL, value=False), "proprio", (5,), 1)
    with pytest.raises(ValueError, match="no value head"):
        diagnosis.value_calibration(m, episode(), discount=0.9, tail=5)
