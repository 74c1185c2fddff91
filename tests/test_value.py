"""The RSSM's value head: TD(λ) targets, training apart from the world model, planning with it, the flag."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script
from toy_batches import toy_batch

from world_model.learned.checkpoint import load_model, read_checkpoint
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.rssm import RSSM, LatentState, RSSMConfig
from world_model.learned.training import TrainConfig, lambda_returns, make_adam, train_step

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16)
CONFIG = TrainConfig(batch=4, length=10, value_discount=0.5)  # a short effective horizon: learned in few steps


def batch(seed: int) -> dict[str, torch.Tensor]:
    return toy_batch(seed)


def model(value: bool) -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(dataclasses.replace(SMALL, value=value), "proprio", (5,), 1)


def test_lambda_returns_follow_their_definition() -> None:
    g = torch.Generator().manual_seed(0)
    r, v, gamma = torch.rand(3, 7, generator=g), torch.rand(3, 7, generator=g), 0.9
    mc = lambda_returns(r, v, gamma, 1.0)  # λ = 1: discounted rewards to the end, then the last value
    for t in range(6):
        want = sum(gamma**k * r[:, t + 1 + k] for k in range(6 - t)) + gamma ** (6 - t) * v[:, 6]
        torch.testing.assert_close(mc[:, t], want)
    torch.testing.assert_close(lambda_returns(r, v, gamma, 0.0), r[:, 1:] + gamma * v[:, 1:])  # one-step TD
    lam = 0.7  # λ-return: the (1 − λ)λ^(n−1)-weighted mix of n-step returns, the rest on the longest
    nstep = [sum(gamma**k * r[:, 1 + k] for k in range(n)) + gamma**n * v[:, n] for n in range(1, 7)]
    mix = sum((1 - lam) * lam ** (n - 1) * nstep[n - 1] for n in range(1, 6)) + lam**5 * nstep[5]
    torch.testing.assert_close(lambda_returns(r, v, gamma, lam)[:, 0], mix)
    with pytest.raises(AssertionError, match=r"value must be \[B, L\] = \[3, 7\]"):
        lambda_returns(r, v[:, :6], gamma, lam)


def test_the_value_head_learns_and_leaves_the_world_model_as_without_it() -> None:
    plain, valued = model(False), model(True)
    pa, va = make_adam(plain, CONFIG), make_adam(valued, CONFIG)
    losses = []
    for step in range(100):
        b = batch(step % 3)
        base, _ = train_step(plain, pa, b, CONFIG, torch.Generator().manual_seed(step))
        parts, finite = train_step(valued, va, b, CONFIG, torch.Generator().manual_seed(step))
        assert finite and parts["loss"] == base["loss"]  # the reported loss is the world model's, value apart
        losses.append(parts["value_loss"])
    a, b = plain.state_dict(), valued.state_dict()
    assert sorted(set(b) - set(a)) == ["value_head.0.bias", "value_head.0.weight", "value_head.2.bias",
                                       "value_head.2.weight"]  # fmt: skip
    for k in a:  # detached states, its own clip, per-parameter Adam: the world model is bit for bit the same
        assert torch.equal(a[k], b[k]), k
    assert sum(losses[-5:]) < 0.4 * sum(losses[:5]), losses
    with pytest.raises(ValueError, match="no value head"):
        plain.value(plain.initial_state(1))


@pytest.mark.parametrize("fast", [True, False])
def test_planning_adds_the_value_of_the_last_imagined_state(fast: bool) -> None:
    m = model(True).eval()
    start = m.initial_state(1)
    candidates = torch.rand(6, 4, 1, generator=torch.Generator().manual_seed(1)) * 2 - 1
    gamma = 0.9
    with_value = LatentEvaluator(m, start, 4, discount=gamma, seed=3, fast=fast).evaluate(candidates)
    without = LatentEvaluator(m, start, 4, discount=gamma, seed=3, fast=fast, value=False).evaluate(candidates)
    # The same noise, the plain path: the states the evaluator ended in, and their value.
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        states = m.imagine(LatentState(*(x.expand(6, -1) for x in start)), candidates, generator=g)
        last = m.value(LatentState(states.deter[:, -1], states.stoch[:, -1]))
    torch.testing.assert_close(with_value - without, gamma**4 * last, rtol=1e-4, atol=1e-5)
    plain = model(False).eval()  # no head: value=True changes nothing
    torch.testing.assert_close(LatentEvaluator(plain, start, 4, seed=3, fast=fast).evaluate(candidates),
                               LatentEvaluator(plain, start, 4, seed=3, fast=fast, value=False).evaluate(candidates))


def test_the_value_flag_trains_a_head_that_loads_and_must_match_on_resume(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    r = run_script("train_model", *common, "--steps", 3, "--value", "on")
    assert r.returncode == 0, r.stderr[-2000:]
    payload = read_checkpoint(out)
    assert payload["model_config"]["value"] is True and "value_head.0.weight" in payload["model"]
    loaded, _ = load_model(out, expect_task="cartpole-swingup")
    assert loaded.value_head is not None
    refused = run_script("train_model", *common, "--steps", 5, "--value", "off", "--resume")
    assert "--value off differs from the run" in one_line_error(refused, 2, "train_model")
    assert read_checkpoint(out)["step"] == 3


def test_run_mpc_plans_with_or_without_the_value_and_records_which(tiny_dataset: Path, tmp_path: Path) -> None:
    import json

    trained = {}
    for value in ("on", "off"):
        trained[value] = tmp_path / f"model-{value}"
        r = run_script("train_model", "--data", tiny_dataset, "--out", trained[value], "--preset", "tiny", "--rerun",
                       "off", "--threads", "1", "--steps", 2, "--value", value)  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]
    common = ["--preset", "tiny", "--episodes", 1, "--episode-steps", 40, "--rerun", "off", "--threads", "1"]
    settings = {}
    for value in ("on", "off"):
        out = tmp_path / f"mpc-{value}"
        r = run_script("run_mpc", "--model", trained["on"], "--value", value, "--out", out, *common)
        assert r.returncode == 0, r.stderr[-2000:]
        settings[value] = json.loads((out / "results.json").read_text())["settings"]["value"]
    assert settings == {"on": True, "off": False}
    without = run_script("run_mpc", "--model", trained["off"], "--value", "off", "--out", tmp_path / "x", *common)
    assert "has no value head" in one_line_error(without, 2, "run_mpc")
    sim = run_script("run_mpc", "--model", "sim", "--task", "cartpole-swingup", "--value", "on", "--out",
                     tmp_path / "y", *common)  # fmt: skip
    assert "applies to a trained model only" in one_line_error(sim, 2, "run_mpc")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


@pytest.mark.parametrize("value", [True, False])
def test_the_latent_agent_plans_with_the_value_only_when_asked(value: bool) -> None:
    import numpy as np

    from planner import make_optimizer
    from planner.mpc import MPC
    from world_model.agents.agent import LatentAgent

    agent = LatentAgent(model(True), MPC(make_optimizer("cem", (3, 1), population=8, elites=2, iterations=1)),
                        value=value)  # fmt: skip
    agent(np.zeros(5, np.float32))
    assert agent.evaluator is not None and agent.evaluator.value is value
