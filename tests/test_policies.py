"""Parametric policies (planner/policies.py) and policy evaluators (world_model/policy_eval.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from planner import make_optimizer, optimize
from planner.policies import LinearPolicy, MLPPolicy, make_policy
from world_model.agents.policy_eval import (
    LatentPolicyEvaluator,
    SimulatorPolicyEvaluator,
    ToyPolicyEvaluator,
    filter_starts,
)
from world_model.learned.rssm import RSSM
from world_model.policy_files import PolicyError, load_policy, save_policy
from world_model.sim.observations import batch_observation, flat_observation
from world_model.sim.rewards import StateBatch
from world_model.toy.worlds import LinearQuadratic, PointMass

torch.set_num_threads(1)


def _theta(p: int, dim: int, seed: int = 0, scale: float = 0.5) -> torch.Tensor:
    return scale * torch.randn(p, dim, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------- policies
@pytest.mark.parametrize("kind", ["linear", "mlp"])
def test_policy_shapes_bounds_and_rows(kind: str) -> None:
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 4.0])
    pol = make_policy(kind, 3, low, high, obs_mean=[1.0, 0.0, -1.0], obs_std=[2.0, 1.0, 0.5], hidden=5)
    assert pol.dim == (2 * 4 if kind == "linear" else 5 * 3 + 5 + 2 * 5 + 2)
    theta = _theta(4, pol.dim, scale=3.0)
    obs = torch.randn(4, 6, 3, generator=torch.Generator().manual_seed(1)) * 5
    a = pol.act(theta, obs)
    assert a.shape == (4, 6, 2)
    assert (a >= low).all() and (a <= high).all()
    # Row p is policy p alone: the same as acting one policy at a time.
    for p in range(4):
        assert torch.allclose(a[p], pol.act(theta[p : p + 1], obs[p : p + 1])[0])
    # θ = 0 is the middle of the box everywhere.
    assert torch.allclose(pol.act(torch.zeros(1, pol.dim), obs[:1]), torch.tensor([0.0, 2.0]).expand(1, 6, 2))
    with pytest.raises(AssertionError, match=r"theta must be \[P, "):
        pol.act(theta[:, :-1], obs)
    with pytest.raises(AssertionError, match=r"obs must be \[P=4, M, 3\]"):
        pol.act(theta, obs[..., :2])


def test_linear_policy_is_the_formula() -> None:
    pol = LinearPolicy(2, -2.0, 2.0, obs_mean=[1.0, 1.0], obs_std=[2.0, 4.0])
    W, b = torch.tensor([[0.3, -0.7]]), torch.tensor([0.1])
    o = torch.tensor([3.0, -3.0])
    expect = 2.0 * torch.tanh(W @ ((o - 1.0) / torch.tensor([2.0, 4.0])) + b)
    assert torch.allclose(pol.act_one(torch.cat([W.flatten(), b]), o), expect)


@pytest.mark.parametrize("kind", ["linear", "mlp"])
def test_save_load_round_trip(kind: str, tmp_path: Path) -> None:
    pol = make_policy(kind, 5, [-1.0], [1.0], obs_mean=torch.arange(5.0), obs_std=torch.full((5,), 3.0), hidden=7)
    theta = _theta(1, pol.dim, seed=3)[0]
    path = save_policy(tmp_path / "policy.pt", pol, theta)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]  # no temp file left behind
    again, theta2 = load_policy(path)
    assert type(again) is type(pol) and again.to_dict() == pol.to_dict() and torch.equal(theta2, theta)
    obs = torch.randn(1, 3, 5)
    assert torch.equal(again.act(theta2[None], obs), pol.act(theta[None], obs))


def test_bad_policy_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(PolicyError, match="no policy file"):
        load_policy(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(PolicyError, match=r"junk\.pt: unreadable"):
        load_policy(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(PolicyError, match="not a policy file"):
        load_policy(tmp_path / "other.pt")
    pol = LinearPolicy(3, -1.0, 1.0)
    save_policy(tmp_path / "ok.pt", pol, pol.zeros())
    payload = torch.load(tmp_path / "ok.pt", weights_only=True)
    torch.save({**payload, "theta": torch.zeros(2)}, tmp_path / "short.pt")
    with pytest.raises(PolicyError, match="theta must be 4 finite numbers"):
        load_policy(tmp_path / "short.pt")
    torch.save({**payload, "kind": "rnn"}, tmp_path / "kind.pt")
    with pytest.raises(PolicyError, match="unknown policy kind 'rnn'"):
        load_policy(tmp_path / "kind.pt")
    with pytest.raises(ValueError, match="theta must have 4 entries"):
        save_policy(tmp_path / "bad.pt", pol, torch.zeros(5))


# ---------------------------------------------------------------------- the LQR toy
def _lqr_setup() -> tuple[LinearQuadratic, torch.Tensor, float]:
    world = LinearQuadratic()
    g = torch.Generator().manual_seed(0)
    starts = torch.stack([world.initial_state(g) for _ in range(24)])
    K, _ = world.lqr()
    x, cost = starts.clone(), torch.zeros(len(starts), dtype=torch.float64)
    for _ in range(50):  # the LQR gain's finite-horizon cost from the same starts
        u = -x @ K.T
        cost, x = cost + world.stage_cost(x, u), world.transition(x, u)
    return world, starts, float(cost.mean())


@pytest.mark.parametrize(("name", "options"), [("cmaes", {}), ("cem", {"population": 64, "elites": 8,
                                                                       "min_std": 0.01})])
def test_policy_search_on_lqr_matches_the_lqr_gain(name: str, options: dict) -> None:
    """A tanh-linear policy found by search costs within 3% of u = −Kx (CEM needs the book's ε floor)."""
    world, starts, lqr_cost = _lqr_setup()
    pol = LinearPolicy(2, world.action_low, world.action_high)
    ev = ToyPolicyEvaluator(world, pol, starts, horizon=50, discount=1.0)
    opt = make_optimizer(name, shape=(pol.dim,), low=-2.0, high=2.0, seed=0, **options)
    result = optimize(opt, ev, iterations=50)
    cost = -float(ev.evaluate(result.best_candidate[None])[0])
    assert lqr_cost * 0.99 < cost < lqr_cost * 1.03, (cost, lqr_cost)
    # The evaluator's Û for θ = 0 (u = 0) is the uncontrolled cost, far worse.
    assert -float(ev.evaluate(torch.zeros(1, pol.dim))[0]) > 2 * lqr_cost


def test_toy_batched_equals_loop_and_E_batches() -> None:
    world = PointMass()
    pol = MLPPolicy(4, [-1.0, -1.0], [1.0, 1.0], hidden=6)
    starts = torch.stack([world.initial_state(torch.Generator().manual_seed(s)) for s in range(5)])
    ev = ToyPolicyEvaluator(world, pol, starts, horizon=12, noise_std=0.05, seed=4)
    theta = _theta(6, pol.dim)
    batched = ev.rollout(theta)
    loop = torch.cat([ev.evaluate(theta[i : i + 1]) for i in range(6)])
    assert torch.equal(batched.returns, loop)
    assert batched.rewards.shape == (6, 12) and batched.stderr.shape == (6,)
    assert torch.equal(ev.evaluate(theta.reshape(2, 3, -1)), loop.reshape(2, 3))
    assert ev.actions(theta).shape == (6, 5, 12, 2)
    with pytest.raises(ValueError, match=r"candidates must be \[N, \*\[" + str(pol.dim)):
        ev.evaluate(theta[:, :-1])


def test_standard_error_falls_as_one_over_root_m() -> None:
    """Identical starts, so the spread is the process noise alone: stderr(m)·√m stays roughly constant
    (each stderr averaged over 12 noise seeds, since one estimate from a small m is itself noisy)."""
    world = LinearQuadratic()
    pol = LinearPolicy(2, world.action_low, world.action_high)
    theta = torch.tensor([[-0.3, -0.45, 0.0]])
    errors = {}
    for m in (8, 32, 128):
        starts = torch.tensor([[0.5, -0.5]]).expand(m, 2)
        runs = [ToyPolicyEvaluator(world, pol, starts, horizon=30, discount=0.99, noise_std=0.1, seed=1000 * m + s)
                for s in range(12)]  # fmt: skip
        errors[m] = float(np.mean([float(ev.rollout(theta).stderr[0]) for ev in runs]))
    assert 1.5 < errors[8] / errors[32] < 2.7 and 1.5 < errors[32] / errors[128] < 2.7, errors
    noiseless = ToyPolicyEvaluator(world, pol, torch.tensor([[0.5, -0.5]]).expand(4, 2), horizon=30)
    assert float(noiseless.rollout(theta).stderr[0]) == 0.0


# ---------------------------------------------------------------------- MuJoCo
def _env(name: str, **kw):
    from data.envs import make_env

    return make_env(name, seed=0, **kw)


@pytest.mark.parametrize("name", ["cartpole-swingup", "reacher-easy", "cheetah-run", "cup-catch", "walker-walk",
                                  "pendulum-swingup"])
def test_vectorized_observation_equals_get_observation(name: str) -> None:
    env = _env(name)
    env.reset(seed=1)
    physics, task = env.physics, env.dm_env.task
    fn = batch_observation(task, physics.model.ptr)
    assert fn is not None
    rng = np.random.default_rng(0)
    qpos, qvel, expect = [], [], []
    for _ in range(6):
        for _ in range(2):
            env.step(rng.uniform(env.action_low, env.action_high))
        qpos.append(physics.data.qpos.copy())
        qvel.append(physics.data.qvel.copy())
        expect.append(flat_observation(task, physics))
    batch = StateBatch(model=physics.model.ptr, qpos=np.stack(qpos), qvel=np.stack(qvel), ctrl=np.zeros((6, 0)))
    np.testing.assert_allclose(fn(batch), np.stack(expect), atol=1e-9)
    assert np.stack(expect).shape[1] == env.obs_shape[0]


def _starts(env, m: int, seed: int = 10) -> list:
    out = []
    for i in range(m):
        env.reset(seed=seed + i)
        out.append(env.physics.copy(share_model=False))
    return out


@pytest.mark.parametrize(("name", "repeat"), [("cartpole-swingup", 8), ("reacher-easy", 4)])
def test_simulator_return_equals_the_real_episode(name: str, repeat: int) -> None:
    """The policy evaluator's rollout (vectorized observations and rewards) against a real episode: 20 decisions."""
    env = _env(name, episode_steps=20 * repeat)
    assert env.action_repeat == repeat
    pol = LinearPolicy(env.obs_shape[0], env.action_low, env.action_high)
    theta = _theta(1, pol.dim, seed=2, scale=1.0)
    start = _starts(env, 1, seed=5)
    with SimulatorPolicyEvaluator.from_env(env.dm_env, start, pol, 20, repeat, discount=1.0, nthread=0) as ev:
        predicted = float(ev.evaluate(theta)[0])
        planned = ev.actions(theta)[0, 0]
    obs, total, done, t = env.reset(seed=5), 0.0, False, 0
    while not done:
        action = pol.act_one(theta[0], obs).numpy()
        assert np.allclose(action, planned[t].numpy(), atol=1e-6)
        obs, reward, done = env.step(action)
        total, t = total + reward, t + 1
    assert t == 20 and predicted == pytest.approx(total, abs=1e-6)
    if name == "reacher-easy":
        assert total > 0  # the episode touched the target at least once: the reward's target was checked


@pytest.mark.parametrize(("name", "observations"), [("cartpole-swingup", "auto"), ("reacher-easy", "auto"),
                                                    ("cartpole-swingup", "python")])
def test_simulator_batched_equals_loop(name: str, observations: str) -> None:
    env = _env(name)
    repeat = env.action_repeat
    pol = LinearPolicy(env.obs_shape[0], env.action_low, env.action_high)
    starts = _starts(env, 3)
    theta = _theta(4, pol.dim, seed=1, scale=1.0)
    with SimulatorPolicyEvaluator.from_env(env.dm_env, starts, pol, 6, repeat, nthread=2,
                                           observations=observations) as ev:
        batched = ev.rollout(theta)
        loop = torch.cat([ev.evaluate(theta[i : i + 1]) for i in range(4)])
        per_start = ev.per_start_returns(theta)
    assert torch.allclose(batched.returns, loop, atol=1e-6) and torch.isfinite(loop).all()
    expect_stderr = per_start.std(-1, correction=1) / math.sqrt(3)
    assert torch.allclose(batched.stderr, expect_stderr.float(), atol=1e-5)
    # Each start is its own episode: one start alone gives that column.
    with SimulatorPolicyEvaluator.from_env(env.dm_env, starts[1:2], pol, 6, repeat, nthread=0) as one:
        assert torch.allclose(one.per_start_returns(theta)[:, 0], per_start[:, 1], atol=1e-9)


def test_simulator_refuses_a_policy_that_does_not_fit() -> None:
    env = _env("cartpole-swingup")
    with pytest.raises(ValueError, match="observations have 5 entries, the policy expects 4"):
        SimulatorPolicyEvaluator.from_env(env.dm_env, _starts(env, 1), LinearPolicy(4, -1.0, 1.0), 5, 8)


# ---------------------------------------------------------------------- the learned model
def _tiny_rssm() -> RSSM:
    torch.manual_seed(0)
    model = RSSM("proprio", (5,), 1, deter=16, stoch=4, hidden=16, layers=1, embed=16)
    return model.eval()


def test_latent_batched_equals_loop_with_common_noise() -> None:
    model = _tiny_rssm()
    obs = torch.randn(3, 7, 5, generator=torch.Generator().manual_seed(0))
    actions = torch.rand(3, 7, 1, generator=torch.Generator().manual_seed(1)) * 2 - 1
    actions[:, 0] = 0
    starts = filter_starts(model, obs, actions, [0, 3, 6])
    with torch.no_grad():
        full = model.observe(obs, actions, sample=False)
    assert torch.allclose(starts.deter[1], full.states.deter[1, 3])
    assert torch.allclose(starts.stoch[2], full.last.stoch[2])
    pol = LinearPolicy(5, -1.0, 1.0)
    ev = LatentPolicyEvaluator(model, pol, starts, horizon=8, sample=True, seed=3)
    theta = _theta(5, pol.dim, scale=2.0)
    batched = ev.rollout(theta)
    loop = torch.cat([ev.evaluate(theta[i : i + 1]) for i in range(5)])
    assert torch.allclose(batched.returns, loop, atol=1e-5)
    assert torch.equal(ev.evaluate(theta), batched.returns)  # the same noise every call
    assert batched.stderr.shape == (5,) and ev.actions(theta).shape == (5, 3, 8, 1)
    other = LatentPolicyEvaluator(model, pol, starts, horizon=8, sample=True, seed=4)
    assert not torch.allclose(other.evaluate(theta), batched.returns)
    with pytest.raises(ValueError, match="the policy maps 4 -> 1"):
        LatentPolicyEvaluator(model, LinearPolicy(4, -1.0, 1.0), starts, horizon=8)


# ---------------------------------------------------------------------- priors for MPC
def test_a_prior_is_the_last_candidate_of_each_decision_and_its_start() -> None:
    from planner.mpc import MPC

    prior = torch.full((4, 1), 0.5)
    calls, firsts = [], []

    def source() -> torch.Tensor:
        calls.append(1)
        return prior

    def record(i: int, candidates: torch.Tensor, returns: torch.Tensor, state: dict) -> None:
        firsts.append((i, candidates.clone(), state["mean"].clone() if "mean" in state else None))

    opt = make_optimizer("cem", shape=(4, 1), seed=0, population=10, elites=3, iterations=2)
    mpc = MPC(opt, iterations=2, prior=source)
    sphere = lambda c: -((c - 0.2) ** 2).sum((-1, -2))  # noqa: E731
    mpc.act(sphere, callback=record)
    assert len(calls) == 1 and torch.equal(firsts[0][1][-1], prior)  # the first batch's last row, once per decision
    assert not torch.equal(firsts[1][1][-1], prior)
    # The search started at the prior: every first-batch row but the prior is mean 0.5 + std · noise.
    again = make_optimizer("cem", shape=(4, 1), seed=0, population=10, elites=3, iterations=2)
    again.start_at(prior)
    assert torch.equal(firsts[0][1][:-1], again.ask()[:-1])
    mpc.act(sphere, callback=record)
    assert len(calls) == 2 and torch.equal(firsts[2][1][-1], prior)
    hj = MPC(make_optimizer("hooke-jeeves", shape=(4, 1), seed=0), iterations=1, prior=source)
    hj.act(sphere, callback=record)
    assert torch.equal(firsts[-1][1][-1], prior)  # a family without a mean still gets the candidate
    with pytest.raises(ValueError, match="a prior plans one environment"):
        MPC(lambda e: make_optimizer("cem", shape=(4, 1), seed=e), envs=2, prior=source)
