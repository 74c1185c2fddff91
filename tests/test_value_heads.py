"""--value-heads K: the value as two-hot heads with a slow target (the min of a random pair bootstraps their TD(λ)
targets): what learns from what, the targets, planning with it, the flags."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script
from toy_batches import toy_batch

from world_model.learned.checkpoint import load_model
from world_model.learned.critic import two_hot, two_hot_loss
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.rssm import RSSM, LatentState, RSSMConfig
from world_model.learned.training import TrainConfig, lambda_returns, make_adam, train_step, v_ensemble_loss

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value_heads=2)
CONFIG = TrainConfig(batch=4, length=10, value_tau=0.5)


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    return toy_batch(seed, reward_scale=3)


def model(**changes: object) -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(dataclasses.replace(SMALL, **changes), "proprio", (5,), 1)


def test_the_heads_replace_the_value_head_start_at_zero_and_leave_the_world_model_alone() -> None:
    m = model()
    assert m.value_head is None and m.v_ensemble is not None and m.has_terminal_value
    states = LatentState(torch.randn(3, 16), torch.randn(3, 4))
    assert torch.allclose(m.value(states), torch.zeros(3), atol=1e-6)  # the uniform two-hot: symexp(~0)
    assert torch.equal(m.terminal_value(states), m.value(states))
    head_ids = {id(p) for p in m.head_parameters()}
    assert {id(p) for p in m.v_ensemble.parameters()} <= head_ids
    assert not {id(p) for p in m.v_target.parameters()} & {id(p) for p in m.model_parameters()}
    torch.manual_seed(0)
    plain = RSSM.from_config(dataclasses.replace(SMALL, value_heads=0), "proprio", (5,), 1)
    for (k, a), (_, b) in zip(plain.state_dict().items(), m.state_dict().items(), strict=False):
        assert torch.equal(a, b), k  # the heads come last: the world model draws the same initial weights
    for bad in ({"value": True}, {"actor": True, "value": True}):
        with pytest.raises(ValueError, match="value_heads=2 replaces the value head"):
            model(**bad)
    # The world model's update is the same with or without the heads (their loss reads detached states).
    b = batch()
    updated = []
    for net in (model(), plain):
        opt, g = make_adam(net, CONFIG), torch.Generator().manual_seed(1)
        train_step(net, opt, b, CONFIG, g)
        updated.append({k: v for k, v in net.state_dict().items() if not k.startswith("v_")})
    for k in updated[1]:
        assert torch.equal(updated[0][k], updated[1][k]), k


def test_the_targets_bootstrap_from_the_slow_copy_and_the_heads_learn_them() -> None:
    m = model()
    b = batch()
    states = m.observe(b["obs"], b["action"], sample=False).states.detach()
    with torch.no_grad():  # a target that differs from the live heads: 5 and 8 everywhere, so the min is 5
        for head, v in zip(m.v_target.heads, (5.0, 8.0), strict=True):
            head[-1].bias.copy_(two_hot(torch.tensor(v)).clamp_min(1e-12).log())
    boot = m.v_target(states.features()).min(0).values
    assert torch.allclose(boot, torch.full_like(boot, 5.0), rtol=1e-4)
    want = lambda_returns(b["reward"], boot, CONFIG.value_discount, CONFIG.value_lambda)
    logits = m.v_ensemble.logits(states.features())[:, :, :-1]
    manual = two_hot_loss(logits, want.expand(2, *want.shape)).mean()
    assert torch.allclose(v_ensemble_loss(m, states, b["reward"], CONFIG), manual)
    opt = torch.optim.Adam(m.v_ensemble.parameters(), lr=3e-3)
    error = lambda: (m.v_ensemble(states.features())[:, :, :-1] - want).abs().mean().item()  # noqa: E731
    first = error()
    for _ in range(300):
        opt.zero_grad()
        v_ensemble_loss(m, states, b["reward"], CONFIG).backward()
        opt.step()
    assert error() < 0.25 * first, (first, error())
    # train_step moves the target towards the heads by value_tau.
    before = [p.clone() for p in m.v_target.parameters()]
    train_step(m, make_adam(m, CONFIG), b, CONFIG, torch.Generator().manual_seed(0))
    for t0, t1, s in zip(before, m.v_target.parameters(), m.v_ensemble.parameters(), strict=True):
        assert torch.allclose(t1, t0 + CONFIG.value_tau * (s - t0), atol=1e-6)


def test_an_upper_expectile_lifts_the_heads_above_the_mean_target() -> None:
    m, b = model(), batch()
    states = m.observe(b["obs"], b["action"], sample=False).states.detach()
    values = []
    for tau in (0.5, 0.9):
        torch.manual_seed(0)
        net = RSSM.from_config(SMALL, "proprio", (5,), 1)
        noisy = b["reward"] + torch.randn(4, 10, generator=torch.Generator().manual_seed(2))  # spread targets
        opt = torch.optim.Adam(net.v_ensemble.parameters(), lr=3e-3)
        config = dataclasses.replace(CONFIG, value_expectile=tau)
        for _ in range(200):
            opt.zero_grad()
            v_ensemble_loss(net, states, noisy, config).backward()
            opt.step()
        values.append(net.value(states).mean().item())
    assert values[1] > values[0], values


def test_planning_adds_the_heads_mean_and_the_flags_train_and_refuse(tmp_path: Path) -> None:
    m = model()
    with torch.no_grad():
        for head in m.v_ensemble.heads:
            head[-1].bias.normal_()
    belief = LatentState(torch.randn(1, 16), torch.randn(1, 4))
    candidates = torch.rand(5, 3, 1) * 2 - 1
    with torch.no_grad():
        with_v, without = (LatentEvaluator(m, belief, 3, sample=False, fast=False, value=v).evaluate(candidates)
                           for v in (True, False))  # fmt: skip
        start = LatentState(*(x.expand(5, -1) for x in belief))
        last = m.imagine(start, candidates, sample=False).at(-1)
        assert torch.allclose(with_v - without, m.value(last).reshape(with_v.shape), atol=1e-5)
    flags = ["--task", "cartpole-swingup", "--episode-steps", 160, "--seed-episodes", 2, "--updates-per-episode", 4,
             "--preset", "tiny", "--rerun", "off", "--threads", 1, "--env-steps", 480]  # fmt: skip
    out = tmp_path / "run"
    r = run_script("train_agent", *flags, "--value-heads", 2, "--value-tau", 0.05, "--value-expectile", 0.7,
                   "--out", out)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    trained, _ = load_model(out)[:2]
    assert trained.v_ensemble is not None and len(trained.v_ensemble.heads) == 2
    for extra, text in ((["--value-heads", 2, "--value", "on"], "--value-heads 2 replaces the value head"),
                        (["--value-heads", 2, "--q-heads", 2], "--value-heads 2 takes no actor or Q heads"),
                        (["--value-tau", 0.1], "--value-tau 0.1 applies to V heads: add --value-heads K"),
                        (["--value-heads", 1], "--value-heads: expected 0 or an integer >= 2")):  # fmt: skip
        got = one_line_error(run_script("train_agent", *flags, *extra, "--out", tmp_path / "bad"), 2, "train_agent")
        assert text in got, got
    assert not (tmp_path / "bad").exists()
