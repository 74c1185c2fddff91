"""Numerical faults: NaN/inf from the model or the environment never becomes an executed plan, and a
non-finite training loss stops train_model with one clear line, keeping the last good checkpoint
(or, with ``--on-nonfinite skip``, skips and counts the batch).

How the training fault is injected, for real: the episode store refuses non-finite values, but not
absurd finite ones. A reward of 1e30 is a valid float32, and its squared error overflows float32 to
inf inside the ELBO — as a badly scaled reward from a user's own data would. The test trains a
little on clean data, rewrites the training episodes with such rewards (valid files), and resumes.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_script

from planner import OPTIMIZERS, make_optimizer
from planner.mpc import MPC

H, A = 5, 2


def small(name: str) -> dict[str, object]:
    """Small populations, for the options this optimizer has."""
    wanted = {"population": 16, "elites": 4, "iterations": 3}
    return {k: v for k, v in wanted.items() if k in OPTIMIZERS[name].defaults}


def sphere(x: torch.Tensor, target: float = 0.5) -> torch.Tensor:
    """``[..., N, H, A]`` -> ``[..., N]``: higher is better, best at ``target`` everywhere."""
    return -((x - target) ** 2).flatten(-2).sum(-1)


def mpc_for(name: str, envs: int = 1, warm_start: bool = True, seed: int = 0) -> MPC:
    make = lambda e: make_optimizer(name, (H, A), low=-1.0, high=1.0, seed=seed + e, **small(name))  # noqa: E731
    return MPC(make if envs > 1 else make(0), envs=envs, warm_start=warm_start, iterations=3)


def record_warnings(fn):  # noqa: ANN001, ANN201
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn()
    return out, [w for w in caught if issubclass(w.category, RuntimeWarning) and "finite return" in str(w.message)]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")], ids=["nan", "+inf", "-inf"])
def test_all_nonfinite_first_decision_executes_the_bounds_middle(bad: float) -> None:
    mpc = MPC(make_optimizer("cem", (H, A), low=torch.tensor([-1.0, 0.0]), high=torch.tensor([1.0, 2.0]),
                             population=16, elites=4), iterations=2)  # fmt: skip
    action, caught = record_warnings(lambda: mpc.act(lambda c: torch.full(c.shape[:1], bad)))
    assert torch.equal(action, torch.tensor([0.0, 1.0]))  # the middle of [-1, 1] x [0, 2]
    assert mpc.last_plan.fallback and torch.equal(mpc.last_plan.solution, torch.tensor([[0.0, 1.0]] * H))
    assert mpc.last_plan.best_return == -math.inf
    assert len(caught) == 1


def test_all_nan_decision_executes_the_previous_plan_shifted_and_warns_once() -> None:
    mpc = mpc_for("cem")
    first = mpc.act(sphere)
    plan = mpc.last_plan.solution.clone()
    assert not mpc.last_plan.fallback and torch.isfinite(plan).all()
    nan = lambda c: torch.full(c.shape[:1], float("nan"))  # noqa: E731  a model gone NaN everywhere
    action, caught = record_warnings(lambda: mpc.act(nan))
    assert mpc.last_plan.fallback
    expected = torch.cat([plan[1:], torch.zeros(1, A)])  # shifted, the end padded with the middle
    assert torch.equal(mpc.last_plan.solution, expected) and torch.equal(action, plan[1])
    assert len(caught) == 1
    _, caught = record_warnings(lambda: [mpc.act(nan) for _ in range(3)])  # still NaN: once per controller
    assert caught == [] and torch.equal(mpc.last_plan.solution, torch.cat([plan[4:], torch.zeros(4, A)]))
    mpc.reset()  # a new episode: no previous plan, and the optimizer plans normally again
    again = mpc.act(sphere)
    assert torch.equal(again, first) and not mpc.last_plan.fallback


def test_batched_environments_fall_back_only_where_every_return_is_nonfinite() -> None:
    mpc = mpc_for("icem", envs=3)
    mpc.act(lambda c: sphere(c))
    previous = mpc.last_plan.solution.clone()  # [E, H, A]

    def half_broken(c: torch.Tensor) -> torch.Tensor:  # env 1: all NaN; env 2: NaN for half the candidates
        r = sphere(c)
        r[1] = float("nan")
        r[2, ::2] = float("inf")
        return r

    actions, caught = record_warnings(lambda: mpc.act(half_broken))
    assert mpc.last_plan.fallback.tolist() == [False, True, False] and len(caught) == 1
    assert torch.equal(mpc.last_plan.solution[1], torch.cat([previous[1, 1:], torch.zeros(1, A)]))
    assert torch.isfinite(actions).all() and actions.abs().max() <= 1


@pytest.mark.parametrize("warm_start", [True, False], ids=["warm", "cold"])
@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_every_optimizer_executes_finite_plans_when_returns_are_partly_nonfinite(name: str, warm_start: bool) -> None:
    """NaN for every candidate whose first action leans right, +inf for some others, whole decisions of NaN
    in between: each executed action is finite and within bounds, and the search still finds finite returns.
    Both ways between decisions: the shifted plan (warm start) and a new search (PlaNet's)."""
    mpc = mpc_for(name, warm_start=warm_start)
    g = torch.Generator().manual_seed(0)

    def flaky(c: torch.Tensor) -> torch.Tensor:
        r = sphere(c, target=-0.3)
        r[c[:, 0, 0] > 0.2] = float("nan")
        r[torch.rand(r.shape, generator=g) < 0.2] = float("inf")
        return r

    nan = lambda c: torch.full(c.shape[:1], float("nan"))  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for decision in range(8):
            action = mpc.act(nan if decision in (3, 4) else flaky)
            plan = mpc.last_plan
            assert torch.isfinite(action).all() and action.abs().max() <= 1, (decision, action)
            assert torch.isfinite(plan.solution).all() and plan.solution.abs().max() <= 1
            assert bool(plan.fallback) == (decision in (3, 4))
            if decision not in (3, 4):
                assert math.isfinite(plan.best_return), (decision, plan.best_return)


def test_latent_agent_with_a_diverged_model_acts_finitely() -> None:
    """A model whose reward head went NaN (as after a diverged update): the agent still returns finite actions."""
    from world_model.agents.agent import LatentAgent
    from world_model.learned.rssm import RSSM
    from world_model.presets import PRESETS

    torch.manual_seed(0)
    model = RSSM.from_config(PRESETS["tiny"].model, "proprio", (5,), 1).eval()
    with torch.no_grad():
        for p in model.reward_head.parameters():
            p.fill_(float("nan"))
    agent = LatentAgent(model, MPC(make_optimizer("cem", (H, 1), population=16, elites=4), iterations=2))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        actions = [agent(np.zeros(5, np.float32)) for _ in range(3)]
    assert all(np.isfinite(a).all() and a.shape == (1,) for a in actions)
    assert agent.mpc.last_plan.fallback
    assert sum("finite return" in str(w.message) for w in caught) == 1


# ---------------------------------------------------------------------------------------------- training

TRAIN = ["--preset", "tiny", "--threads", 1, "--val-fraction", 0.25, "--val-batches", 1, "--eval-every", 5,
         "--checkpoint-every", 5, "--rerun", "off"]


def poison(data: Path, reward: float = 1e30) -> list[int]:
    """Rewrite every training episode (all but the last, held out) with huge finite rewards; valid files."""
    from data.store import EpisodeStore, check_episode

    store = EpisodeStore.open(data)
    done = []
    for entry in store.entries()[:-1]:
        ep = store.load(entry.index)
        ep["reward"][1:] = reward
        check_episode(ep, store.meta)  # the store accepts it: finite, right layout
        with open(entry.path, "wb") as f:
            np.savez_compressed(f, **ep)
        done.append(entry.index)
    EpisodeStore.open(data).verify()
    return done


def test_nonfinite_loss_stops_keeps_the_checkpoint_and_skip_counts(tmp_path: Path) -> None:
    data, out = tmp_path / "data", tmp_path / "model"
    r = run_script("collect_data", "--task", "cartpole-swingup", "--episodes", 4, "--episode-steps", 160,
                   "--out", data)
    assert r.returncode == 0, r.stderr
    assert run_script("train_model", "--data", data, "--out", out, "--steps", 10, *TRAIN).returncode == 0
    good = (out / "latest.pt").read_bytes()
    before = torch.load(out / "latest.pt", weights_only=True)
    assert poison(data)

    stopped = run_script("train_model", "--data", data, "--out", out, "--steps", 20, "--resume", *TRAIN)
    # Mid-run, the progress bar's lines come first; the error is the one line after them.
    assert stopped.returncode == 1 and "Traceback" not in stopped.stderr, stopped.stderr[-3000:]
    line = stopped.stderr.strip().splitlines()[-1]
    assert line.startswith("train_model.py: error: ") and sum("error" in x for x in stopped.stderr.splitlines()) == 1
    assert "non-finite loss at step 11 (loss=inf" in line or "non-finite loss at step 11 (loss=nan" in line, line
    assert f"kept the last good checkpoint {out / 'latest.pt'} (step 10)" in line and "--on-nonfinite skip" in line
    assert (out / "latest.pt").read_bytes() == good  # untouched, and it still loads
    from world_model.learned.checkpoint import load_model

    model, _ = load_model(out)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    steps = [int(x.split('"step": ')[1].split(",")[0]) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [5, 10]

    skipped = run_script("train_model", "--data", data, "--out", out, "--steps", 14, "--resume",
                         "--on-nonfinite", "skip", *TRAIN)
    assert skipped.returncode == 0, skipped.stderr[-2000:]
    after = torch.load(out / "latest.pt", weights_only=True)
    assert after["step"] == 14 and after["extra"]["skipped"] == 4
    for k, v in before["model"].items():  # every batch held a poisoned reward: no update was applied
        assert torch.equal(v, after["model"][k]), k
    last = (out / "metrics.jsonl").read_text().splitlines()[-1]
    assert '"step": 14' in last and '"skipped": 4' in last
