"""--value-updates N for V (issue 35 item 3): extra updates of the value head or the V ensemble alone, on the batch's
filtered states, each with its target's Polyak step; what they refuse."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script
from toy_batches import toy_batch

from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig, make_adam, train_step

BASE = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16)
CONFIG = TrainConfig(batch=4, length=10, value_tau=0.5, value_expectile=0.7)


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    return toy_batch(seed, reward_scale=3)


def model(**changes: object) -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(dataclasses.replace(BASE, **changes), "proprio", (5,), 1)


@pytest.mark.parametrize("heads", [{"value": True}, {"value_heads": 2}])
def test_extra_updates_move_the_value_alone(heads: dict[str, object]) -> None:
    runs = {}
    for n in (1, 3):
        m = model(**heads)
        cfg = dataclasses.replace(CONFIG, value_updates=n)
        opt = make_adam(m, cfg)
        for step in range(2):
            values, finite = train_step(m, opt, batch(step), cfg, torch.Generator().manual_seed(1))
            assert finite, values
        runs[n] = m
    value_names = ("value_head", "v_ensemble", "v_target")
    for (name, a), (_, b) in zip(runs[1].state_dict().items(), runs[3].state_dict().items(), strict=True):
        # The world model saw the same batches and noise: its weights are bit for bit the same.
        assert torch.equal(a, b) == (not name.startswith(value_names)), name
    if "value_heads" in heads:  # the target took a Polyak step after each of the extra updates too
        moved = [not torch.equal(a, b) for a, b in zip(runs[1].v_target.parameters(), runs[3].v_target.parameters(),
                                                         strict=True)]  # fmt: skip
        assert all(moved)


def test_the_value_of_an_actor_or_no_value_takes_no_extra_updates() -> None:
    for heads in ({}, {"value": True, "actor": True}):
        m = model(**heads)
        cfg = dataclasses.replace(CONFIG, value_updates=2, value_expectile=0.5)
        with pytest.raises(ValueError, match="value_updates=2 needs Q heads, V heads, or the value head without"):
            train_step(m, make_adam(m, cfg), batch(), cfg, torch.Generator().manual_seed(1))


def test_the_flag_trains_and_is_refused_without_a_value(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    bad = run_script("train_model", *common, "--steps", 2, "--value-updates", 2)
    assert "--value-updates 2 needs value heads that learn apart" in one_line_error(bad, 2, "train_model")
    assert not out.exists()
    r = run_script("train_model", *common, "--steps", 3, "--value", "on", "--value-updates", 3)
    assert r.returncode == 0, r.stderr[-2000:]
    assert torch.load(out / "latest.pt", weights_only=False)["train_config"]["value_updates"] == 3
