"""The toy worlds against their closed forms, and the race's terrains against their stated optima."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from world_model.toy.terrains import TERRAINS, TRAPS_PIECES, make_terrain
from world_model.toy.worlds import LinearQuadratic, PointMass

D = torch.float64


# ----------------------------------------------------------------- LQR
def test_riccati_optimum_is_the_cost_of_its_actions_and_a_minimum() -> None:
    w = LinearQuadratic()
    x0 = torch.tensor([0.7, -0.4], dtype=D)
    for h in (1, 5, 12):
        u = w.optimal_actions(x0, h)
        best = w.optimal_cost(x0, h)
        assert torch.allclose(w.cost(x0, u), best, rtol=1e-12)
        # Every perturbation costs more, by exactly the quadratic form (no first-order term).
        g = torch.Generator().manual_seed(h)
        du = 0.1 * torch.randn(64, h, 1, generator=g, dtype=D)
        assert (w.cost(x0, u + du) > best).all()
        lin = w.cost(x0, u + 1e-4 * du) - best
        assert (lin.abs() < 1e-6).all()  # O(ε²): the gradient at the optimum is zero


def test_optimal_controls_stay_inside_the_bounds() -> None:
    # u is linear in x0, so the extremes over the start box are at its corners.
    w = LinearQuadratic()
    corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=2)), dtype=D) * w.start_bound
    for h in (1, 10, 50, 200):
        assert w.optimal_actions(corners, h).abs().max() < 0.8 * w.action_high
    K, _ = w.lqr()
    assert (corners @ K.T).abs().max() < 0.8 * w.action_high


def test_infinite_horizon_gain_solves_the_riccati_equation_and_stabilizes() -> None:
    w = LinearQuadratic()
    K, P = w.lqr()
    A, B, Q, R = w.A, w.B, w.Q, w.R
    dare = Q + A.T @ P @ A - A.T @ P @ B @ torch.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert torch.allclose(dare, P, atol=1e-9)
    assert torch.linalg.eigvals(A - B @ K).abs().max() < 1
    # Long finite horizons converge to it.
    assert torch.allclose(w.riccati(300)[0][0], K, atol=1e-8)
    x0 = torch.tensor([1.0, 0.5], dtype=D)
    assert torch.isclose(w.receding_horizon_cost(x0, 300, 400), x0 @ P @ x0, rtol=1e-6)


def test_lqr_evaluator_is_minus_the_cost_and_aligns_rows_with_states() -> None:
    w = LinearQuadratic()
    states = torch.tensor([[1.0, 0.0], [-0.5, 0.8], [0.0, -1.0]], dtype=D)
    u = torch.randn(3, 7, 6, 1, generator=torch.Generator().manual_seed(0))
    batched = w.evaluator(states, 6).evaluate(u)
    assert batched.shape == (3, 7) and batched.dtype == torch.float32
    for e in range(3):
        single = w.evaluator(states[e], 6).evaluate(u[e])
        assert torch.allclose(batched[e], single)
        assert torch.allclose(single.double(), -w.cost(states[e], u[e]), rtol=1e-6)
    # The rows really differ by state: scoring row e from another state changes the values.
    assert not torch.allclose(batched[0], w.evaluator(states[1], 6).evaluate(u[0]))
    roll = w.evaluator(states, 6).rollout(u)
    assert roll.rewards.shape == (3, 7, 6) and roll.states.shape == (3, 7, 6, 2)
    assert torch.allclose(roll.rewards.sum(-1), roll.returns)


@pytest.mark.parametrize(
    ("states", "shape", "match"),
    [
        (torch.zeros(2), (4, 6, 2), r"\[N, \*\[6, 1\]\]"),  # wrong action dim, message names the shape
        (torch.zeros(2), (3, 4, 6, 1), r"need states"),  # [E, N, ...] against one state
        (torch.zeros(3, 2), (4, 6, 1), r"\[E, N, \*\[6, 1\]\]"),  # [N, ...] against E states
        (torch.zeros(3, 2), (2, 4, 6, 1), r"need states \[2, 2\]"),  # E mismatch
    ],
)
def test_lqr_evaluator_refuses_misshapen_batches(states: torch.Tensor, shape: tuple, match: str) -> None:
    ev = LinearQuadratic().evaluator(states, 6)
    with pytest.raises(ValueError, match=match):
        ev.evaluate(torch.zeros(shape))


def test_lqr_environment_episode() -> None:
    w = LinearQuadratic(episode_length=5)
    x = w.reset(3)
    assert torch.equal(x, w.reset(3)) and not torch.equal(x, w.reset(4))
    x = w.reset(3)
    assert x.abs().max() <= w.start_bound
    total, done, steps = 0.0, False, 0
    while not done:
        u = torch.tensor([0.5])
        expected = -float(w.stage_cost(x, u.double()))
        x, r, done = w.step(u)
        assert r == pytest.approx(expected)
        total += r
        steps += 1
    assert steps == 5
    with pytest.raises(RuntimeError, match="episode is over"):
        w.step(torch.tensor([0.0]))
    # Actions are clipped to the bounds.
    w.reset(0)
    x_big, *_ = w.step(torch.tensor([100.0]))
    w.reset(0)
    x_max, *_ = w.step(torch.tensor([w.action_high]))
    assert torch.equal(x_big, x_max)
    with pytest.raises(ValueError, match=r"action must be \[1\]"):
        w.step(torch.zeros(2))


# ----------------------------------------------------------------- point mass
def test_point_mass_dynamics_and_reward() -> None:
    w = PointMass(goal=(0.5, -0.5), dt=0.1)
    x = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=D)
    x1 = w.transition(x, torch.tensor([1.0, -1.0], dtype=D))
    assert torch.allclose(x1, torch.tensor([0.11, -0.01, 1.1, -0.1], dtype=D))
    assert float(w.reward(x, torch.zeros(2, dtype=D), x1)) == pytest.approx(-float(np.hypot(0.39, 0.49)))
    x0 = w.reset(1)
    assert torch.equal(x0[2:], torch.zeros(2, dtype=D))
    # At rest with no push the mass stays put: the return is H times minus the distance.
    u = torch.zeros(1, 3, 2)
    ret = w.evaluator(x0, 3).evaluate(u)
    assert float(ret[0]) == pytest.approx(-3 * float(w.distance(x0)), rel=1e-6)


# ----------------------------------------------------------------- terrains
@pytest.mark.parametrize("name", list(TERRAINS))
def test_terrain_optimum_is_where_it_says(name: str) -> None:
    t = make_terrain(name)
    res = 401
    img = t.image(res)
    axis = t.axis(res)
    assert img.shape == (res, res) and img.dtype == np.float32
    i, j = np.unravel_index(np.argmax(img), img.shape)
    cell = axis[1] - axis[0]
    assert abs(axis[j] - t.optimum[0]) <= cell and abs(axis[i] - t.optimum[1]) <= cell
    assert t.optimum_value >= img.max() - 1e-6
    # Inside the success disk the value falls strictly with the distance (the disk is in the basin).
    g = torch.Generator().manual_seed(0)
    angles = torch.rand(64, generator=g, dtype=D) * 2 * np.pi
    radii = torch.linspace(0, t.radius, 50, dtype=D)
    rays = torch.tensor(t.optimum, dtype=D) + radii[:, None, None] * torch.stack(
        [angles.cos(), angles.sin()], -1
    )  # [R, 64, 2]
    values = t.function(rays)
    assert (values[1:] < values[:-1]).all()
    assert t.success(torch.tensor(t.optimum)) and not t.success(torch.tensor(t.optimum) + 1.01 * t.radius)


def test_traps_hold_local_optima_below_the_success_disk() -> None:
    t = TERRAINS["traps"]
    rim = float(t.function(torch.tensor([t.optimum[0] + t.radius, t.optimum[1]], dtype=D)))
    for mx, my, h, _ in TRAPS_PIECES[1:]:
        m = torch.tensor([mx, my], dtype=D)
        around = m + 0.05 * torch.tensor([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1]], dtype=D)
        assert float(t.function(m)) == pytest.approx(h)  # the trap's peak is its own piece's
        assert (t.function(around) < h).all()  # a strict local maximum
        assert h < rim  # below anything in the success disk
    # The box's center, where the single-point methods start, lies in the broad trap's region.
    center = torch.zeros(2, dtype=D)
    mx, my, h, w = TRAPS_PIECES[1]
    assert float(t.function(center)) == pytest.approx(h - (mx**2 + my**2) / w**2)


def test_rugged_has_local_optima_near_integer_offsets() -> None:
    t = TERRAINS["rugged"]
    c = torch.tensor(t.optimum, dtype=D)
    for offset in ([1.0, 0.0], [0.0, -2.0], [2.0, 1.0]):
        # Ascend from the offset point on a fine local grid: it stays next to it, short of the optimum.
        p = c + torch.tensor(offset, dtype=D)
        grid = p + torch.stack(torch.meshgrid(*[torch.linspace(-0.3, 0.3, 61, dtype=D)] * 2, indexing="ij"), -1)
        values = t.function(grid)
        k = int(torch.argmax(values))
        peak = grid.reshape(-1, 2)[k]
        assert torch.linalg.vector_norm(peak - p) < 0.1
        assert float(values.max()) < t.optimum_value - 0.5


def test_terrain_evaluator_shapes() -> None:
    t = TERRAINS["bowl"]
    assert t.evaluate(torch.zeros(5, 2)).shape == (5,)
    assert t.evaluate(torch.zeros(3, 5, 2)).shape == (3, 5)
    with pytest.raises(ValueError, match=r"\[N, \*\[2\]\]"):
        t.evaluate(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="unknown terrain 'nope'; choose from: bowl, traps, rugged"):
        make_terrain("nope")
