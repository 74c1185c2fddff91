"""The RSSM's actor head (Dreamer's, learned in imagination): its training apart, planning with it, the flags."""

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
from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig, elbo, make_adam, train_step

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value=True)
CONFIG = TrainConfig(batch=4, length=10, actor_horizon=5)


def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    return toy_batch(seed)


def model(actor: bool) -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(dataclasses.replace(SMALL, actor=actor), "proprio", (5,), 1)


def test_an_actor_needs_the_value_head() -> None:
    with pytest.raises(ValueError, match="needs the value head"):
        RSSM.from_config(dataclasses.replace(SMALL, value=False, actor=True), "proprio", (5,), 1)


def test_the_actor_learns_apart_and_the_world_model_steps_as_without_it() -> None:
    plain, acting = model(False), model(True)
    for m in (plain, acting):
        train_step(m, make_adam(m, CONFIG), batch(), CONFIG, torch.Generator().manual_seed(1))
    # same initial weights (the actor head is made last), same world-model gradient: the same step
    for (name, p), q in zip(plain.named_parameters(), acting.parameters(), strict=False):
        if not name.startswith("value_head"):
            assert torch.equal(p, q), name
    start = model(True)
    moved = [not torch.equal(a, b) for a, b in zip(start.actor_head.parameters(), acting.actor_head.parameters(),
                                                   strict=True)]  # fmt: skip
    assert all(moved)


def test_the_value_head_takes_only_its_own_loss_and_the_actor_only_its_own() -> None:
    m = model(True)
    twin = copy.deepcopy(m)
    opt = make_adam(m, dataclasses.replace(CONFIG, grad_clip=1e9))
    train_step(m, opt, batch(), dataclasses.replace(CONFIG, grad_clip=1e9), torch.Generator().manual_seed(3))
    obs, action, reward = (torch.as_tensor(batch()[k]) for k in ("obs", "action", "reward"))
    twin.train()
    _, parts = elbo(twin, obs, action, reward, CONFIG, torch.Generator().manual_seed(3))
    want_v = torch.autograd.grad(parts["value_loss"], list(twin.value_head.parameters()), retain_graph=True)
    want_a = torch.autograd.grad(parts["actor_loss"], list(twin.actor_head.parameters()))
    for p, g in zip(m.value_head.parameters(), want_v, strict=True):
        assert torch.allclose(p.grad, g, atol=1e-6)
    for p, g in zip(m.actor_head.parameters(), want_a, strict=True):
        assert torch.allclose(p.grad, g, atol=1e-6)
    assert opt.param_groups[1]["lr"] == CONFIG.actor_lr and opt.param_groups[0]["lr"] == CONFIG.lr


def test_the_agent_puts_the_actors_plan_among_the_first_candidates_and_keeps_the_warm_start() -> None:
    m = model(True)
    opt = make_optimizer("cem", (3, 1), population=8, elites=2, iterations=2)
    agent = LatentAgent(m, MPC(opt, warm_start=True), seed=0)
    seen = []
    agent(np.zeros(5, np.float32), callback=lambda i, c, r, s: seen.append((i, c.clone(), s["mean"].clone())))
    agent(np.ones(5, np.float32), callback=lambda i, c, r, s: seen.append((i, c.clone(), s["mean"].clone())))
    plan = agent.actor_plan()
    first = [c for i, c, _ in seen if i == 0]
    assert torch.allclose(first[-1][-1], plan)
    # the search starts at the shifted plan, not at the actor's (prior_start=False)
    assert agent.mpc.prior_start is False
    off = LatentAgent(m, MPC(make_optimizer("cem", (3, 1), population=8, elites=2, iterations=1)), actor=False)
    assert off.mpc.prior is None


def test_the_actor_flag_trains_resumes_and_plans(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    bad = run_script("train_model", *common, "--steps", 2, "--actor", "on", "--value", "off")
    assert "--actor on needs the value head" in one_line_error(bad, 2, "train_model")
    r = run_script("train_model", *common, "--steps", 2, "--actor", "on")
    assert r.returncode == 0, r.stderr[-2000:]
    loaded, _ = load_model(out, expect_task="cartpole-swingup")
    assert loaded.actor_head is not None and loaded.value_head is not None
    refused = run_script("train_model", *common, "--steps", 3, "--actor", "off", "--resume")
    assert "--actor off differs from the run" in one_line_error(refused, 2, "train_model")
    mpc_common = ["--preset", "tiny", "--episodes", 1, "--episode-steps", 40, "--rerun", "off", "--threads", "1"]
    settings = {}
    for flag in ("on", "off"):
        r = run_script("run_mpc", "--model", out, "--actor", flag, "--out", tmp_path / f"mpc-{flag}", *mpc_common)
        assert r.returncode == 0, r.stderr[-2000:]
        settings[flag] = json.loads((tmp_path / f"mpc-{flag}" / "results.json").read_text())["settings"]["actor"]
    assert settings == {"on": True, "off": False}
    sim = run_script("run_mpc", "--model", "sim", "--task", "cartpole-swingup", "--actor", "on", "--out",
                     tmp_path / "y", *mpc_common)  # fmt: skip
    assert "applies to a trained model only" in one_line_error(sim, 2, "run_mpc")


def test_the_actor_imagines_from_an_evenly_spaced_subset_of_the_batch() -> None:
    from world_model.learned.rssm import LatentState
    from world_model.learned.training import actor_critic_losses

    m = model(True)
    starts = LatentState(torch.randn(4, 10, 16), torch.randn(4, 10, 4))
    some = actor_critic_losses(m, starts, dataclasses.replace(CONFIG, actor_starts=8), torch.Generator().manual_seed(0))
    picked = LatentState(*(x.reshape(40, -1)[torch.linspace(0, 39, 8).round().long()] for x in starts))
    want = actor_critic_losses(m, picked, dataclasses.replace(CONFIG, actor_starts=0), torch.Generator().manual_seed(0))
    assert all(torch.allclose(a, b) for a, b in zip(some, want, strict=True))
    every = actor_critic_losses(m, starts, dataclasses.replace(CONFIG, actor_starts=0),
                                torch.Generator().manual_seed(0))
    assert not torch.allclose(some[0], every[0])
