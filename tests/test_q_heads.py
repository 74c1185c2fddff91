"""TD-MPC2's critic (``--q-heads``): the two-hot loss, the target, what learns from what, planning, the flags."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import one_line_error, run_script
from toy_batches import toy_batch

from planner import make_optimizer
from planner.mpc import MPC
from world_model.agents.agent import LatentAgent
from world_model.learned.checkpoint import load_model
from world_model.learned.critic import (
    VMAX,
    polyak,
    random_pair_min,
    symexp,
    symlog,
    two_hot,
    two_hot_loss,
    two_hot_value,
)
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.rssm import RSSM, LatentState, RSSMConfig
from world_model.learned.training import TrainConfig, make_adam, q_losses, train_step

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, actor=True, q_heads=2)
CONFIG = TrainConfig(batch=4, length=10, q_rollout=3, q_starts=0)


def batch(seed: int = 0, reward: float | None = None) -> dict[str, torch.Tensor]:
    """The toy batch, or with a constant ``reward`` in place of its own (drawn from no generator)."""
    b = toy_batch(seed)
    return b if reward is None else {**b, "reward": torch.full((4, 10), reward)}


def model(**changes: object) -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(dataclasses.replace(SMALL, **changes), "proprio", (5,), 1)


def test_two_hot_encodes_a_value_that_decodes_back_and_its_loss_is_least_there() -> None:
    x = torch.tensor([0.0, 0.3, -2.0, 7.5, 250.0, -900.0])
    code = two_hot(x)
    assert torch.allclose(code.sum(-1), torch.ones(6)) and ((code > 0).sum(-1) <= 2).all()
    assert torch.allclose(two_hot_value(code.clamp_min(1e-30).log()), x, rtol=1e-4, atol=1e-4)
    assert torch.allclose(two_hot_value(two_hot(torch.tensor([1e9])).log()), symexp(torch.tensor(VMAX)))  # clamped
    logits = torch.randn(6, 101, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.1)
    for _ in range(1000):
        opt.zero_grad()
        two_hot_loss(logits, x).sum().backward()
        opt.step()
    assert torch.allclose(symlog(two_hot_value(logits.detach())), symlog(x), atol=0.01)


def test_the_target_moves_by_tau_and_the_pessimistic_pair_is_a_minimum() -> None:
    source, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = copy.deepcopy(target)
    polyak(target, source, 0.25)
    for t, b, s in zip(target.parameters(), before.parameters(), source.parameters(), strict=True):
        assert torch.allclose(t, 0.75 * b + 0.25 * s)
    values = torch.tensor([[1.0, 5.0], [3.0, 2.0]])
    assert torch.equal(random_pair_min(values, None), torch.tensor([1.0, 2.0]))
    five = torch.arange(5.0)[:, None].expand(5, 7)
    picked = random_pair_min(five, torch.Generator().manual_seed(0))
    assert (picked == picked[0]).all() and picked[0] in five[:4, 0]  # the smaller of two distinct heads


def test_the_model_needs_the_actor_and_no_value_head_and_two_heads() -> None:
    with pytest.raises(ValueError, match="need the actor head"):
        model(actor=False)
    with pytest.raises(ValueError, match="either the value head or Q heads"):
        model(value=True)
    with pytest.raises(ValueError, match="at least 2 heads"):
        model(q_heads=1)


def test_each_loss_trains_only_its_own_heads_and_the_world_model_steps_as_without_them() -> None:
    m = model()
    twin = copy.deepcopy(m)
    train_step(m, make_adam(m, CONFIG), batch(), CONFIG, torch.Generator().manual_seed(1))
    # The world model steps as a model whose heads take no gradient into it: compare with a plain step of the twin
    # in which the heads' losses are dropped (its Q and actor heads then stay where they were).
    from world_model.learned.training import elbo_and_states

    obs, action, reward = (batch()[k] for k in ("obs", "action", "reward"))
    twin.train()
    opt = make_adam(twin, CONFIG)
    loss, parts, states = elbo_and_states(twin, obs, action, reward, CONFIG, torch.Generator().manual_seed(1))
    opt.zero_grad()
    q_grads = torch.autograd.grad(parts["value_loss"], [p for p in twin.parameters() if p.requires_grad],
                                  retain_graph=True, allow_unused=True)  # fmt: skip
    heads = {id(p) for p in twin.q_ensemble.parameters()}
    for p, g in zip([p for p in twin.parameters() if p.requires_grad], q_grads, strict=True):
        # the heads' hidden layers take none yet (their output layers start at zero), the rest never any
        assert (g is not None) == (id(p) in heads) or (g is not None and g.abs().sum() == 0)
    a_grads = torch.autograd.grad(parts["actor_loss"], list(twin.actor_head.parameters()), retain_graph=True)
    assert all(g.abs().sum() > 0 for g in a_grads)
    (loss - CONFIG.value_scale * parts["value_loss"]).backward()
    torch.nn.utils.clip_grad_norm_(twin.model_parameters(), CONFIG.grad_clip)
    opt.step()
    for name, p in m.named_parameters():
        if name.startswith(("q_", "actor_head")):
            continue
        assert torch.allclose(p, dict(twin.named_parameters())[name], atol=1e-7), name
    # every head's output layer moved (its hidden layers had no gradient yet), and the target by tau towards it
    for head, before in zip(m.q_ensemble.heads, twin.q_ensemble.heads, strict=True):
        assert not torch.equal(head[-1].weight, before[-1].weight)
    for t, q, q0 in zip(m.q_target.parameters(), m.q_ensemble.parameters(), twin.q_target.parameters(), strict=True):
        assert torch.allclose(t, (1 - CONFIG.q_tau) * q0 + CONFIG.q_tau * q, atol=1e-7)


def test_the_heads_learn_the_return_of_a_constant_reward() -> None:
    # r = 1 everywhere and gamma = 0.5: every state and action is worth 1 / (1 - gamma) = 2
    m = model(q_discount=0.5)
    cfg = dataclasses.replace(CONFIG, q_tau=0.1, value_updates=4, lr=3e-3)
    opt = make_adam(m, cfg)
    g = torch.Generator().manual_seed(0)
    for step in range(80):
        train_step(m, opt, batch(step % 4, reward=1.0), cfg, g)
    data = batch(0, reward=1.0)
    with torch.no_grad():
        seen = m.observe(data["obs"], data["action"], sample=False).states
        seen = LatentState(*(x.reshape(40, -1) for x in seen))
        q = m.q(seen, torch.rand(40, 1) * 2 - 1)
        v = m.terminal_value(seen)
    assert q.shape == (2, 40) and v.shape == (40,)
    assert torch.allclose(v, torch.full((40,), 2.0), atol=0.1), v


def test_value_updates_step_the_heads_alone() -> None:
    one, more = model(), model()
    for m, n in ((one, 1), (more, 3)):
        cfg = dataclasses.replace(CONFIG, value_updates=n)
        train_step(m, make_adam(m, cfg), batch(), cfg, torch.Generator().manual_seed(1))
    for (name, a), b in zip(one.named_parameters(), more.parameters(), strict=True):
        assert torch.equal(a, b) == (not name.startswith(("q_", "actor_head"))), name


def test_q_rollouts_start_from_evenly_spaced_states_with_steps_after_them() -> None:
    m = model()
    for head in m.q_ensemble.heads:  # away from Q = 0, where every subset's loss is the same
        torch.nn.init.normal_(head[-1].weight, std=0.5)
    states = LatentState(torch.randn(4, 10, 16), torch.randn(4, 10, 4))
    obs, action, reward = (batch()[k] for k in ("obs", "action", "reward"))
    some = q_losses(m, states, action, reward, dataclasses.replace(CONFIG, q_starts=6), torch.Generator())
    every = q_losses(m, states, action, reward, CONFIG, torch.Generator())
    assert all(torch.isfinite(x) for x in (*some, *every)) and not torch.allclose(some[0], every[0])
    with pytest.raises(ValueError, match="q_rollout must be in"):
        q_losses(m, states, action, reward, dataclasses.replace(CONFIG, q_rollout=10), torch.Generator())


def test_planning_discounts_the_rewards_and_adds_gamma_h_times_q_at_the_actors_action() -> None:
    m = model(q_discount=0.9).eval()
    belief = LatentState(torch.randn(1, 16), torch.randn(1, 4))
    candidates = torch.rand(6, 3, 1) * 2 - 1
    ev = LatentEvaluator(m, belief, 3, sample=False, fast=False)
    assert ev.discount == 0.9 == m.planning_discount
    with torch.no_grad():
        start = LatentState(*(x.expand(6, -1) for x in belief))
        states = m.imagine(start, candidates, sample=False)
        rewards = m.reward(states)
        last = LatentState(states.deter[:, -1], states.stoch[:, -1])
        q = m.q(last, m.policy(last)).mean(0)
    want = (rewards * torch.tensor([1.0, 0.9, 0.81])).sum(-1) + 0.9**3 * q
    assert torch.allclose(ev.evaluate(candidates), want, atol=1e-5)
    fast = LatentEvaluator(m, belief, 3, sample=False)
    assert torch.allclose(fast.evaluate(candidates), want, atol=1e-4)
    plain = LatentEvaluator(m, belief, 3, sample=False, fast=False, value=False)
    assert torch.allclose(plain.evaluate(candidates), (rewards * torch.tensor([1.0, 0.9, 0.81])).sum(-1), atol=1e-5)


def test_the_actors_samples_are_among_the_candidates_of_every_iteration() -> None:
    m = model().eval()
    opt = make_optimizer("cem", (3, 1), population=64, elites=4, iterations=3)
    agent = LatentAgent(m, MPC(opt, warm_start=True), seed=0)
    assert agent.policy_samples == 3 and agent.mpc.prior_every and not agent.mpc.prior_start  # round(64 * 24 / 512)
    seen = []
    agent(np.zeros(5, np.float32), callback=lambda i, c, r, s: seen.append((i, c.clone())))
    assert agent.actor_plan().shape == (3, 3, 1)
    assert [i for i, _ in seen] == [0, 1, 2]
    plans = seen[0][1][-3:]  # the decision's plans, drawn once, the last 3 candidates of every iteration
    assert all(torch.equal(c[-3:], plans) for _, c in seen)
    mean_path, state = [], agent.belief
    with torch.no_grad():
        for _ in range(3):
            a = m.policy(state)
            mean_path.append(a[0])
            state = m.prior_step(state, a)
    assert torch.allclose(plans[0], torch.stack(mean_path))  # the first is the actor's mean plan
    assert not torch.allclose(plans[1], plans[0])
    for name in ("icem", "mppi"):
        other = LatentAgent(m, MPC(make_optimizer(name, (3, 1), population=64, iterations=2)), seed=0)
        got: list[torch.Tensor] = []
        other(np.zeros(5, np.float32), callback=lambda i, c, r, s, got=got: got.append(c.clone()))
        assert len(got) == 2 and torch.equal(got[0][-3:], got[1][-3:]), name
        assert torch.allclose(got[0][-3][:, 0], torch.stack(mean_path)[:, 0]), name


def test_the_flag_trains_resumes_plans_and_refuses_what_does_not_fit(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    for flags, message in ((["--q-heads", 1], "expected 0 or an integer >= 2, got 1"),
                           (["--q-heads", 2, "--value", "on"], "--q-heads 2 replaces the value head"),
                           (["--q-heads", 2, "--actor", "off"], "--q-heads 2 learns the actor's return"),
                           (["--q-tau", 0.1], "--q-tau 0.1 applies to Q heads: add --q-heads K"),
                           (["--value-updates", 2], "--value-updates 2 needs value heads")):  # fmt: skip
        bad = run_script("train_model", *common, "--steps", 2, *flags)
        assert message in one_line_error(bad, 2, "train_model")
        assert not out.exists()
    r = run_script("train_model", *common, "--steps", 4, "--q-heads", 2, "--value-updates", 2, "--q-tau", 0.1)
    assert r.returncode == 0, r.stderr[-2000:]
    assert torch.load(out / "latest.pt", weights_only=False)["train_config"]["q_tau"] == 0.1
    loaded, _ = load_model(out, expect_task="cartpole-swingup")
    assert loaded.q_ensemble is not None and loaded.value_head is None and loaded.actor_head is not None
    refused = run_script("train_model", *common, "--steps", 6, "--q-heads", 3, "--resume")
    assert "--q-heads 3 differs from the run" in one_line_error(refused, 2, "train_model")
    mpc_common = ["--preset", "tiny", "--episodes", 1, "--episode-steps", 40, "--rerun", "off", "--threads", "1"]
    for flag in ("on", "off"):
        r = run_script("run_mpc", "--model", out, "--value", flag, "--out", tmp_path / f"mpc-{flag}", *mpc_common)
        assert r.returncode == 0, r.stderr[-2000:]
        settings = json.loads((tmp_path / f"mpc-{flag}" / "results.json").read_text())["settings"]
        assert settings["value"] is (flag == "on") and settings["actor"] is True
