"""An actor head over the data's value (``TrainConfig.actor_value = "data"``, TD-MPC2's pairing): the value and the
world model learn as without the actor, the actor maximizes returns bootstrapped by that value; the flag."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script
from toy_batches import toy_batch

from world_model.learned.checkpoint import read_checkpoint
from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig, elbo, make_adam, train_step

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value=True)
DATA = TrainConfig(batch=4, length=10, actor_horizon=5, actor_value="data", value_expectile=0.7)


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    return toy_batch(seed)


def model(actor: bool) -> RSSM:
    torch.manual_seed(0)  # the actor head is made last: the other layers start the same with or without it
    return RSSM.from_config(dataclasses.replace(SMALL, actor=actor), "proprio", (5,), 1)


def test_the_value_and_the_world_model_learn_as_without_the_actor_which_learns_too() -> None:
    # Given the same noise for the world model each step (the actor's draws come after it), nothing but the actor
    # takes the actor's gradient: the value learns the data's return with its own loss.
    plain, acting = model(False), model(True)
    start = model(True)
    opts = make_adam(plain, DATA), make_adam(acting, DATA)
    for step in range(3):
        for m, opt in zip((plain, acting), opts, strict=True):
            parts, finite = train_step(m, opt, batch(step), DATA, torch.Generator().manual_seed(step))
            assert finite
        assert "actor_loss" in parts
    for (name, p), q in zip(plain.named_parameters(), acting.parameters(), strict=False):
        assert torch.equal(p, q), name  # value head included: it learned the data's return, as without the actor
    assert all(not torch.equal(a, b) for a, b in zip(start.actor_head.parameters(), acting.actor_head.parameters(),
                                                     strict=True))  # fmt: skip


def test_the_imagined_value_is_dreamers_and_an_unknown_choice_is_refused() -> None:
    obs, action, reward = (batch()[k] for k in ("obs", "action", "reward"))
    m = model(True)
    _, data = elbo(m, obs, action, reward, DATA, torch.Generator().manual_seed(1))
    _, plain = elbo(model(False), obs, action, reward, DATA, torch.Generator().manual_seed(1))
    assert data["value_loss"] == plain["value_loss"]
    imagined = dataclasses.replace(DATA, actor_value="imagined", value_expectile=0.5)
    _, dreamer = elbo(m, obs, action, reward, imagined, torch.Generator().manual_seed(1))
    assert dreamer["value_loss"] != data["value_loss"]
    with pytest.raises(ValueError, match="actor_value must be one of"):
        elbo(m, obs, action, reward, dataclasses.replace(DATA, actor_value="both"))


def test_the_flag_needs_the_actor_and_lets_it_take_the_expectile(tiny_dataset: Path, tmp_path: Path) -> None:
    common = ["--data", tiny_dataset, "--preset", "tiny", "--rerun", "off", "--threads", "1", "--steps", 2]
    out = tmp_path / "run"
    r = run_script("train_model", *common, "--out", out, "--actor", "on", "--actor-value", "data",
                   "--value-expectile", "0.7")  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    saved = read_checkpoint(out)["train_config"]
    assert (saved["actor_value"], saved["value_expectile"]) == ("data", 0.7)
    for flags, message in ((["--actor-value", "data"], "--actor-value data needs the actor head"),
                           (["--actor", "on", "--actor-value", "both"], "expected imagined or data, got 'both'")):
        r = run_script("train_model", *common, "--out", tmp_path / "x", *flags)
        assert message in one_line_error(r, 2, "train_model"), flags
        assert not (tmp_path / "x").exists()
