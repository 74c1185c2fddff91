"""--value-rollout k (issue 35 item 1: the value learns on the states the planner queries): V on prior states k
sampled steps out from each filtered state, regressed to the λ-return of the filtered state the data reached."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script
from toy_batches import toy_batch

from world_model.learned.rssm import RSSM, LatentState, RSSMConfig
from world_model.learned.training import Ends, TrainConfig, make_adam, train_step, value_loss, value_rollout_loss

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value=True)
CONFIG = TrainConfig(batch=4, length=10, value_expectile=0.7, value_rollout=3)


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    return toy_batch(seed, reward_scale=3)


def model() -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(SMALL, "proprio", (5,), 1)


def filtered(m: RSSM) -> LatentState:
    b = batch()
    with torch.no_grad():
        return m.observe(b["obs"], b["action"], generator=torch.Generator().manual_seed(1)).states


def test_the_rollout_lands_on_the_state_whose_target_it_takes() -> None:
    """With k prior steps, V is asked at s_{t+k} reached from s_t under a_{t+1..t+k}: check against a hand rollout."""
    m, b = model(), batch()
    states = filtered(m)
    target = torch.randn(4, 9, generator=torch.Generator().manual_seed(2))
    got = value_rollout_loss(m, states, b["action"], target, CONFIG, torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    s = LatentState(states.deter[:, :6].reshape(24, -1), states.stoch[:, :6].reshape(24, -1))
    for j in (1, 2, 3):
        s = m.prior_step(s, b["action"][:, j : j + 6].reshape(24, -1), torch.randn(24, 4, generator=g))
    error = target[:, 3:] - m.value(s).reshape(4, 6)
    want = (torch.where(error < 0, 0.3, 0.7) * error.pow(2)).mean()
    assert torch.allclose(got, want), (got, want)
    # A rollout that crosses an episode's end counts nowhere; one that ends on the terminal row counts.
    ends = Ends(torch.ones(4, 10), torch.zeros(4, 10))
    ends.terminal[0, 2] = 1.0  # row 2 of sequence 0 ends its episode: the starts 0 and 1 cross it (j = 2, 1)
    masked = value_rollout_loss(m, states, b["action"], target, CONFIG, torch.Generator().manual_seed(3), ends)
    keep = torch.ones(4, 6)
    keep[0, :2] = 0.0
    assert torch.allclose(masked, (torch.where(error < 0, 0.3, 0.7) * error.pow(2) * keep).sum() / keep.sum())
    with pytest.raises(ValueError, match=r"value_rollout must be in \[1, 8\]"):
        value_rollout_loss(m, states, b["action"], target, dataclasses.replace(CONFIG, value_rollout=9))


def test_it_adds_to_the_value_loss_and_trains_the_value_alone() -> None:
    m, b = model(), batch()
    states = filtered(m)
    plain = value_loss(m, states, b["reward"], dataclasses.replace(CONFIG, value_rollout=0))
    more = value_loss(m, states, b["reward"], CONFIG, action=b["action"], generator=torch.Generator())
    assert more > plain
    runs = []
    for k in (0, 3):
        mm = model()
        cfg = dataclasses.replace(CONFIG, value_rollout=k)
        train_step(mm, make_adam(mm, cfg), b, cfg, torch.Generator().manual_seed(1))
        runs.append(mm)
    for (name, a), (_, c) in zip(runs[0].state_dict().items(), runs[1].state_dict().items(), strict=True):
        assert torch.equal(a, c) == (not name.startswith("value_head")), name  # the world model takes no gradient


def test_the_flag_trains_and_refuses_what_does_not_fit(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    for flags, message in ((["--value-rollout", 2], "--value-rollout 2 applies to the value head without an actor"),
                           (["--value", "on", "--value-rollout", 40], "--value-rollout 40: sequences of")):  # fmt: skip
        bad = run_script("train_model", *common, "--steps", 2, *flags)
        assert message in one_line_error(bad, 2, "train_model")
        assert not out.exists()
    r = run_script("train_model", *common, "--steps", 3, "--value", "on", "--value-rollout", 2)
    assert r.returncode == 0, r.stderr[-2000:]
    assert torch.load(out / "latest.pt", weights_only=False)["train_config"]["value_rollout"] == 2
