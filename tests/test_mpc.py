"""Receding-horizon MPC: optimality on the LQR toy, batched-environment alignment, warm start, noise."""

from __future__ import annotations

import pytest
import torch

import planner
from planner import MPC
from world_model.toy.worlds import LinearQuadratic, PointMass

H = 10


def cem_factory(world, horizon: int = H, seed: int = 0, **options):  # noqa: ANN001, ANN201
    opts = {"population": 100, "elites": 10, "iterations": 10, **options}
    return lambda e: planner.make_optimizer(
        "cem", shape=(horizon, world.action_dim), low=world.action_low, high=world.action_high, seed=seed + e, **opts
    )


def episode_cost(world: LinearQuadratic, mpc: MPC, seed: int, steps: int) -> float:
    x = world.reset(seed)
    mpc.reset()
    total = 0.0
    for _ in range(steps):
        x, r, _ = world.step(mpc.act(world.evaluator(x, H)))
        total -= r
    return total


@pytest.mark.parametrize(
    ("warm_start", "options"),
    [(True, {"min_std": 0.02}), (False, {})],
    ids=["warm-start", "re-initialized"],
)
def test_cem_mpc_on_lqr_is_within_5_percent_of_the_riccati_optimum(warm_start: bool, options: dict) -> None:
    w = LinearQuadratic()
    steps = 30
    mpc = MPC(cem_factory(w, **options), warm_start=warm_start)
    for seed in (0, 1):
        x0 = w.reset(seed)
        # Closed loop: the exact receding-horizon controller for the same horizon.
        best = float(w.receding_horizon_cost(x0, H, steps))
        cost = episode_cost(w, mpc, seed, steps)
        assert abs(cost / best - 1) <= 0.05, (seed, cost, best)
        # That controller is not the optimum of the whole episode, which bounds every controller from below.
        assert cost >= float(LinearQuadratic(Qf=torch.zeros(2, 2)).optimal_cost(x0, steps))
        # Doing nothing is far outside the tolerance, so the bound above has teeth.
        assert float(w.cost(x0, torch.zeros(steps, 1))) > 1.5 * best
    # Open loop: the first decision's whole plan against the H-step optimum.
    x0 = w.reset(0)
    mpc.reset()
    mpc.act(w.evaluator(x0, H))
    plan = mpc.last_plan
    assert plan.solution.shape == (H, 1) and plan.action.shape == (1,) and plan.evaluations == 1000
    optimum = float(w.optimal_cost(x0, H))
    assert optimum <= float(w.cost(x0, plan.solution)) <= 1.05 * optimum
    assert float(plan.best_return) == pytest.approx(-optimum, rel=0.05)


def test_batched_environments_meet_their_own_states() -> None:
    """E states planned in one batch: each plan equals that environment planned alone, and fits its own state.

    PlaNet's batched planner tiled states in one order and reshaped candidates in another; then row e
    of the candidates is scored from another environment's state and the plans come out permuted or mixed.
    """
    w = LinearQuadratic()
    states = torch.tensor([[1.0, 0.0], [-0.8, 0.6], [0.1, -1.0]], dtype=torch.float64)
    E = states.shape[0]
    mpc = MPC(cem_factory(w, iterations=6), envs=E)
    actions = mpc.act(w.evaluator(states, H))
    assert actions.shape == (E, 1) and mpc.last_plan.solution.shape == (E, H, 1)
    optimal = w.optimal_actions(states, H)  # [E, H, 1]
    for e in range(E):
        alone = MPC(cem_factory(w, iterations=6, seed=e))
        a = alone.act(w.evaluator(states[e], H))
        assert torch.allclose(actions[e], a, atol=1e-5)
        assert torch.allclose(mpc.last_plan.solution[e], alone.last_plan.solution, atol=1e-5)
        # The plan fits its own state, not the others' (so a mix-up would show).
        errors = (mpc.last_plan.solution[e] - optimal.float()).abs().mean((-2, -1))  # [E]
        others = torch.cat([errors[:e], errors[e + 1 :]])
        assert float(errors[e]) < 0.5 * float(others.min()), errors
    # An evaluator with the states misaligned (reversed) does give different plans: the check has teeth.
    wrong = MPC(cem_factory(w, iterations=6), envs=E)
    wrong_actions = wrong.act(w.evaluator(states.flip(0), H))
    assert not torch.allclose(wrong_actions, actions, atol=1e-2)


def test_callback_sees_every_iteration_batched_and_populations_may_shrink() -> None:
    w = LinearQuadratic()
    states = torch.tensor([[1.0, 0.0], [-0.5, 0.5]], dtype=torch.float64)

    def factory(e: int) -> planner.Optimizer:
        return planner.make_optimizer("icem", shape=(H, 1), low=-3, high=3, seed=e, population=64, elites=8,
                                      iterations=4)

    seen: list[tuple] = []
    mpc = MPC(factory, envs=2)
    mpc.act(w.evaluator(states, H), callback=lambda i, c, r, s: seen.append((i, c.shape, r.shape, s["mean"].shape)))
    sizes = [shape[1] for _, shape, _, _ in seen]
    assert [i for i, *_ in seen] == [0, 1, 2, 3]
    assert sizes == sorted(sizes, reverse=True) and sizes[0] > sizes[-1]  # iCEM's decaying population
    for _, c, r, mean in seen:
        assert c[0] == 2 and tuple(c[2:]) == (H, 1) and tuple(r) == tuple(c[:2]) and tuple(mean) == (2, H, 1)
    assert mpc.last_plan.evaluations == sum(sizes)


def test_warm_start_shifts_the_plan_and_reset_reinitializes() -> None:
    w = LinearQuadratic()
    x0 = w.reset(0)
    warm = MPC(cem_factory(w, iterations=4), warm_start=True)
    warm.act(w.evaluator(x0, H))
    opt = warm.optimizers[0]
    solution = warm.last_plan.solution
    assert torch.equal(opt.state["mean"][:-1], solution[1:])  # shifted one step
    assert torch.equal(opt.state["mean"][-1], opt.center[-1])  # the new last step starts at the center

    cold = MPC(cem_factory(w, iterations=4), warm_start=False)
    first = cold.act(w.evaluator(x0, H))
    fresh = cem_factory(w, iterations=4)(0)
    assert torch.equal(cold.optimizers[0].state["mean"], fresh.state["mean"])
    assert torch.equal(cold.optimizers[0].state["std"], fresh.state["std"])
    # Re-initializing keeps the random stream going: the same state planned again draws new samples.
    second = cold.act(w.evaluator(x0, H))
    assert not torch.equal(first, second)
    # reset() between episodes rewinds everything: the first decision replays exactly.
    cold.reset()
    assert torch.equal(cold.act(w.evaluator(x0, H)), first)


def test_exploration_noise_is_seeded_and_within_bounds() -> None:
    w = LinearQuadratic()
    x0 = w.reset(0)

    def actions(seed: int, noise: float) -> tuple[torch.Tensor, torch.Tensor]:
        mpc = MPC(cem_factory(w, iterations=2), envs=4, noise_std=noise, seed=seed)
        a = torch.stack([mpc.act(w.evaluator(x0.expand(4, 2), H)) for _ in range(5)])  # [5, E, A]
        return a, mpc.last_plan.solution[:, 0]

    a, _ = actions(0, 10.0)
    assert a.shape == (5, 4, 1)
    assert (a >= w.action_low).all() and (a <= w.action_high).all()
    assert (a.abs() == w.action_high).any()  # a noise this large hits the bounds
    assert torch.equal(a, actions(0, 10.0)[0])
    assert not torch.equal(a, actions(1, 10.0)[0])
    small, first_steps = actions(0, 0.1)
    assert not torch.equal(small[-1], first_steps) and torch.allclose(small[-1], first_steps, atol=0.5)
    none, first_steps = actions(0, 0.0)
    assert torch.equal(none[-1], first_steps)


def test_point_mass_mpc_reaches_the_goal() -> None:
    w = PointMass(goal=(0.3, -0.2))
    mpc = MPC(cem_factory(w, horizon=10, iterations=5, min_std=0.05))
    x = w.reset(2)
    assert float(w.distance(x)) > 0.5
    distances = []
    done = False
    while not done:
        x, r, done = w.step(mpc.act(w.evaluator(x, 10)))
        distances.append(-r)
    assert max(distances[30:]) < 0.05, distances


def test_mpc_refuses_bad_setups() -> None:
    w = LinearQuadratic()
    opt = cem_factory(w)(0)
    with pytest.raises(ValueError, match="one Optimizer instance plans one environment"):
        MPC(opt, envs=2)
    flat = planner.make_optimizer("cem", shape=(3,), population=10, elites=2)
    with pytest.raises(ValueError, match=r"shape \(H, A\)"):
        MPC(flat)
    mixed = [cem_factory(w)(0), cem_factory(w, horizon=5)(0)]
    with pytest.raises(ValueError, match="differs from environment 0's"):
        MPC(lambda e: mixed[e], envs=2)
    mpc = MPC(opt)
    with pytest.raises(ValueError, match=r"evaluator returned \[100, 1\]"):
        mpc.act(lambda c: torch.zeros(c.shape[0], 1))
    # One environment: the evaluator gets [N, H, A] and a single-state evaluator works unchanged.
    mpc = MPC(opt)
    got = []
    mpc.act(lambda c: got.append(c.shape) or torch.zeros(c.shape[0]))
    assert got[0] == (100, H, 1)


def test_an_evaluator_of_another_horizon_is_refused_before_anything_is_evaluated() -> None:
    from planner import make_optimizer

    class Wrong:
        shape = (7, 1)
        calls = 0

        def evaluate(self, candidates: torch.Tensor) -> torch.Tensor:
            Wrong.calls += 1
            return candidates.sum((-1, -2))

    mpc = MPC(make_optimizer("cem", (5, 1), population=8, elites=2), iterations=2)
    with pytest.raises(ValueError, match=r"scores candidates of shape \[7, 1\], the MPC plans \[5, 1\]"):
        mpc.act(Wrong())
    assert Wrong.calls == 0
