"""The value head's expectile (``TrainConfig.value_expectile``): its loss, what it learns, and its flag."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script

from world_model.learned.checkpoint import read_checkpoint
from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig, expectile_loss, make_adam, train_step, value_loss

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value=True)


def batch(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(4, 10, 5, generator=g)
    noisy = obs[..., 0].sigmoid() + torch.rand(4, 10, generator=g) * 2  # the same states, spread-out rewards
    return {"obs": obs, "action": torch.rand(4, 10, 1, generator=g) * 2 - 1, "reward": noisy}


def test_the_expectile_loss_weighs_errors_by_sign_and_half_is_half_the_squared_error() -> None:
    error = torch.tensor([2.0, -2.0, 1.0, -3.0])
    torch.testing.assert_close(expectile_loss(error, 0.5), 0.5 * error.pow(2).mean())
    assert expectile_loss(torch.tensor([1.0]), 0.9) == pytest.approx(0.9)
    assert expectile_loss(torch.tensor([-1.0]), 0.9) == pytest.approx(0.1)
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match=r"value_expectile must be in \(0, 1\)"):
            expectile_loss(error, bad)


def test_its_minimizer_is_the_expectile_above_the_mean() -> None:
    # The τ-expectile m of samples solves τ·Σ_{x>m}(x − m) = (1 − τ)·Σ_{x<m}(m − x); fit a constant to it.
    x = torch.tensor([0.0, 0.0, 0.0, 1.0, 10.0])
    m = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([m], lr=0.05)
    for _ in range(2000):
        opt.zero_grad()
        expectile_loss(x - m, 0.9).backward()
        opt.step()
    above, below = (x - m.detach()).clamp(min=0).sum(), (m.detach() - x).clamp(min=0).sum()
    torch.testing.assert_close(0.9 * above, 0.1 * below, rtol=1e-3, atol=1e-3)
    assert x.mean() < m.item() < x.max()


def test_a_higher_expectile_learns_a_higher_value_and_half_is_the_plain_value_loss() -> None:
    b = batch(0)
    means = {}
    for tau in (0.5, 0.9):
        torch.manual_seed(0)
        m = RSSM.from_config(SMALL, "proprio", (5,), 1)
        config = TrainConfig(batch=4, length=10, value_discount=0.5, value_expectile=tau)
        opt = make_adam(m, config)
        for step in range(150):
            parts, finite = train_step(m, opt, batch(step % 3), config, torch.Generator().manual_seed(step))
            assert finite
        with torch.no_grad():
            out = m.observe(m.encoder(m.preprocess(b["obs"], None, dequantize=False)), b["action"], embedded=True,
                            sample=False)  # fmt: skip
            means[tau] = m.value(out.states).mean().item()
            if tau == 0.5:  # the expectile branch at τ = 0.5 is the plain loss as written
                plain = value_loss(m, out.states, b["reward"], config)
                half = value_loss(m, out.states, b["reward"], dataclasses.replace(config, value_expectile=0.5 + 1e-9))
                torch.testing.assert_close(plain, half)
    assert means[0.9] > means[0.5] + 0.1, means


def test_the_flag_is_kept_with_the_run_and_refused_without_a_data_value(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    r = run_script("train_model", *common, "--steps", 2, "--value", "on", "--value-expectile", "0.8")
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_checkpoint(out)["train_config"]["value_expectile"] == 0.8
    changed = run_script("train_model", *common, "--steps", 4, "--value-expectile", "0.7", "--resume")
    assert "--value-expectile 0.7 differs from the run" in one_line_error(changed, 2, "train_model")
    same = run_script("train_model", *common, "--steps", 3, "--value-expectile", "0.8", "--resume")  # the run's head
    assert same.returncode == 0, same.stderr[-2000:]
    new = ["--data", tiny_dataset, "--preset", "tiny", "--rerun", "off", "--threads", "1", "--steps", 2]
    for flags, message in ((["--value-expectile", "0.8"], "--value-expectile 0.8 needs the value head"),
                           (["--value-expectile", "0.8", "--actor", "on"], "the actor head's value learns the actor's"),
                           (["--value", "on", "--value-expectile", "1"], "expected a number in (0, 1), got 1")):
        r = run_script("train_model", *new, "--out", tmp_path / "x", *flags)
        assert message in one_line_error(r, 2, "train_model"), flags
        assert not (tmp_path / "x").exists()


def test_the_online_loop_keeps_it_and_resumes_with_it(tmp_path: Path) -> None:
    out = tmp_path / "agent"
    common = ["--task", "cartpole-swingup", "--out", out, "--rerun", "off", "--preset", "tiny", "--episode-steps", 160,
              "--seed-episodes", 1, "--updates-per-episode", 1, "--threads", 1]  # fmt: skip
    r = run_script("train_agent", *common, "--env-steps", 320, "--value", "on", "--value-expectile", "0.8")
    assert r.returncode == 0, r.stderr[-2000:]
    r = run_script("train_agent", *common, "--env-steps", 480, "--value-expectile", "0.8", "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_checkpoint(out)["train_config"]["value_expectile"] == 0.8
