"""One contract every registered optimizer must keep (parametrized over ``planner.OPTIMIZERS``).

Shapes, bounds (asymmetric and per-entry), determinism for a seed, no mutation of inputs,
non-finite returns never chosen, warm-start shift along time, option refusal, and beating random
shooting on a shifted sphere at an equal evaluation budget.
"""

from __future__ import annotations

import math

import pytest
import torch

from planner import OPTIMIZERS, make_optimizer, optimize

NAMES = sorted(OPTIMIZERS)
SHAPES = [(5, 2), (3,)]
LOW, HIGH = -0.5, 2.0


def small(name: str, **extra: object) -> dict[str, object]:
    """Small-budget options, for just the options this optimizer uses (population even for mirrored ES)."""
    wanted = {"population": 20, "elites": 4, **extra}
    return {k: v for k, v in wanted.items() if k in OPTIMIZERS[name].defaults}


def tensor_bounds(shape: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-entry bounds ``[*shape]``: lows from -1 to 0.5, widths from 0.3 to 2."""
    n = math.prod(shape)
    low = torch.linspace(-1.0, 0.5, n).reshape(shape)
    return low, low + torch.linspace(0.3, 2.0, n).flip(0).reshape(shape)


def linear(direction: torch.Tensor):
    """A return that pulls every entry hard against a bound, so clipping matters."""
    return lambda x: (x * direction).flatten(1).sum(1)


def sphere(target: torch.Tensor):
    """Negative squared distance to ``target`` (higher is better)."""
    return lambda x: -((x - target) ** 2).flatten(1).sum(1)


def within(x: torch.Tensor, low: torch.Tensor | float, high: torch.Tensor | float) -> bool:
    return bool(((x >= low) & (x <= high)).all())


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", SHAPES)
def test_ask_shape_and_bounds(name: str, shape: tuple[int, ...]) -> None:
    low, high = tensor_bounds(shape)
    direction = torch.sign(torch.randn(shape, generator=torch.Generator().manual_seed(1)))
    for lo, hi in ((LOW, HIGH), (low, high)):
        opt = make_optimizer(name, shape, low=lo, high=hi, seed=3, **small(name))
        for _ in range(6):
            x = opt.ask()
            assert x.ndim == len(shape) + 1 and tuple(x.shape[1:]) == shape and x.shape[0] >= 1, list(x.shape)
            assert within(x, lo, hi), f"{name} asked outside the bounds"
            opt.tell(x, linear(direction)(x))
            sol = opt.solution()
            assert tuple(sol.shape) == shape and within(sol, lo, hi), f"{name} solution {sol}"
        assert math.isfinite(opt.best_return)
        assert opt.best_candidate is not None and within(opt.best_candidate, lo, hi)


def run(name: str, seed: int, shape: tuple[int, ...], steps: int = 4) -> tuple[list[torch.Tensor], torch.Tensor]:
    opt = make_optimizer(name, shape, low=LOW, high=HIGH, seed=seed, **small(name))
    f = sphere(torch.full(shape, 0.7))
    asks = []
    for _ in range(steps):
        x = opt.ask()
        asks.append(x)
        opt.tell(x, f(x))
    return asks, opt.solution()


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", SHAPES)
def test_same_seed_same_search(name: str, shape: tuple[int, ...]) -> None:
    asks_a, sol_a = run(name, 7, shape)
    asks_b, sol_b = run(name, 7, shape)
    assert all(torch.equal(a, b) for a, b in zip(asks_a, asks_b, strict=True))
    assert torch.equal(sol_a, sol_b)
    # A different seed must change the search, unless the optimizer never draws a random number.
    opt = make_optimizer(name, shape, low=LOW, high=HIGH, seed=7, **small(name))
    for _ in range(4):
        x = opt.ask()
        opt.tell(x, sphere(torch.full(shape, 0.7))(x))
    if torch.equal(opt.generator.get_state(), torch.Generator().manual_seed(7).get_state()):
        pytest.skip(f"{name} draws no random numbers: its search does not depend on the seed")
    asks_c, _ = run(name, 8, shape)
    assert not all(a.shape == c.shape and torch.equal(a, c) for a, c in zip(asks_a, asks_c, strict=True))


@pytest.mark.parametrize("name", NAMES)
def test_reset_replays_the_search(name: str) -> None:
    opt = make_optimizer(name, (5, 2), low=LOW, high=HIGH, seed=2, **small(name))
    first = optimize(opt, sphere(torch.full((5, 2), 0.7)), iterations=3).solution
    opt.reset()
    assert opt.best_return == -math.inf and opt.evaluations == 0
    assert torch.equal(optimize(opt, sphere(torch.full((5, 2), 0.7)), iterations=3).solution, first)


@pytest.mark.parametrize("name", NAMES)
def test_tell_does_not_mutate_inputs(name: str) -> None:
    opt = make_optimizer(name, (5, 2), low=LOW, high=HIGH, seed=0, **small(name))
    for _ in range(3):
        x = opt.ask()
        r = sphere(torch.full((5, 2), 0.7))(x)
        r[0] = float("nan")
        if r.shape[0] > 1:
            r[1] = float("inf")
        x_copy, r_copy = x.clone(), r.clone()
        opt.tell(x, r)
        assert torch.equal(x, x_copy)
        torch.testing.assert_close(r, r_copy, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", SHAPES)
def test_nan_return_never_chosen(name: str, shape: tuple[int, ...]) -> None:
    """Each batch's best candidate is told NaN (and the runner-up +inf): neither may become the best or the plan.

    A candidate told again (an elite carried over) keeps the finite return it earned before, so only
    candidates never told a finite return count as poisoned.
    """
    opt = make_optimizer(name, shape, low=LOW, high=HIGH, seed=4, **small(name))
    f = sphere(torch.full(shape, 0.7))
    poisoned, finite = [], []
    for _ in range(6):
        x = opt.ask()
        r = f(x)
        order = torch.argsort(r, descending=True)
        bad = order[:2] if x.shape[0] > 2 else order[:1]  # keep at least one finite return in the batch
        r[bad[0]] = float("nan")
        r[bad[1:]] = float("inf")
        poisoned.append(x[bad].clone())
        finite.append(x[torch.isfinite(r)].clone())
        opt.tell(x, r)
        sol = opt.solution()
        assert torch.isfinite(sol).all() and within(sol, LOW, HIGH)
        if x.shape[0] > 2:
            assert math.isfinite(opt.best_return), f"{name} best_return {opt.best_return}"
        seen_finite = torch.cat(finite)
        for chosen in [sol] + ([opt.best_candidate] if opt.best_candidate is not None else []):
            hits = (torch.cat(poisoned) == chosen).flatten(1).all(1).any()
            earned = (seen_finite == chosen).flatten(1).all(1).any()
            assert not hits or earned, f"{name} chose a candidate whose return was not finite"


@pytest.mark.parametrize("name", NAMES)
def test_all_nan_batch_is_survived(name: str) -> None:
    opt = make_optimizer(name, (5, 2), low=LOW, high=HIGH, seed=0, **small(name))
    x = opt.ask()
    opt.tell(x, torch.full((x.shape[0],), float("nan")))
    assert opt.best_return == -math.inf and opt.best_candidate is None
    sol = opt.solution()
    assert torch.isfinite(sol).all() and within(sol, LOW, HIGH)
    x = opt.ask()
    assert torch.isfinite(x).all() and within(x, LOW, HIGH)


@pytest.mark.parametrize("name", NAMES)
def test_shift_moves_the_time_axis(name: str) -> None:
    shape, h = (5, 2), 5
    low, high = torch.tensor([-1.0, 0.2]).expand(shape), torch.tensor([0.5, 2.0]).expand(shape)  # per action
    target = (low + high) / 2 + 0.3 * (high - low) * torch.linspace(-1, 1, 10).reshape(shape)
    opt = make_optimizer(name, shape, low=low, high=high, seed=1, **small(name))
    optimize(opt, sphere(target), iterations=4)
    before_state, before_sol = opt.state, opt.solution()
    opt.shift(1)
    assert opt.best_return == -math.inf and opt.best_candidate is None
    after_state, after_sol = opt.state, opt.solution()
    assert tuple(after_sol.shape) == shape and within(after_sol, low, high)
    assert set(after_state) == set(before_state)
    for key, value in after_state.items():
        assert value.shape == before_state[key].shape, f"{name} state {key!r} changed shape"
    if "mean" in before_state:  # a distribution's mean moves one step along time
        assert torch.allclose(after_state["mean"][: h - 1], before_state["mean"][1:])
    if "mean" in before_state and torch.equal(before_sol, opt.clip(before_state["mean"])):
        assert torch.allclose(after_sol[: h - 1], before_sol[1:])
    for _ in range(3):
        x = opt.ask()
        assert tuple(x.shape[1:]) == shape and within(x, low, high)
        opt.tell(x, sphere(target)(x))
    assert within(opt.solution(), low, high)


@pytest.mark.parametrize("name", NAMES)
def test_shift_of_a_flat_shape_keeps_shapes(name: str) -> None:
    opt = make_optimizer(name, (3,), low=LOW, high=HIGH, seed=1, **small(name))
    optimize(opt, sphere(torch.full((3,), 0.7)), iterations=3)
    opt.shift(1)
    assert opt.best_return == -math.inf
    x = opt.ask()
    assert tuple(x.shape[1:]) == (3,) and within(x, LOW, HIGH)
    assert tuple(opt.solution().shape) == (3,)


@pytest.mark.parametrize("name", NAMES)
def test_unknown_option_is_refused_by_name(name: str) -> None:
    with pytest.raises(ValueError, match="no_such_option"):
        make_optimizer(name, (3,), no_such_option=1)


@pytest.mark.parametrize("name", [n for n in NAMES if {"population", "elites"} <= set(OPTIMIZERS[n].defaults)])
def test_more_elites_than_population_is_refused(name: str) -> None:
    with pytest.raises(ValueError, match="elites"):
        make_optimizer(name, (3,), population=10, elites=11)


@pytest.mark.parametrize("name", [n for n in NAMES if n != "random"])
def test_beats_random_shooting_at_equal_budget(name: str) -> None:
    """On a shifted 12-dim sphere in [-0.5, 2]: the final plan's squared distance to the optimum must
    be under a quarter of random shooting's best over the same number of evaluations (mean of 2 seeds)."""
    d, budget = 12, 1600
    target = torch.linspace(-0.3, 1.7, d)[torch.randperm(d, generator=torch.Generator().manual_seed(0))]
    f = sphere(target)
    ours, theirs = [], []
    for seed in (0, 1):
        opt = make_optimizer(name, (d,), low=LOW, high=HIGH, seed=seed, **small(name, population=100, elites=10))
        while opt.evaluations < budget:
            x = opt.ask()
            opt.tell(x, f(x))
        rs = make_optimizer("random", (d,), low=LOW, high=HIGH, seed=seed, population=opt.evaluations)
        ours.append(-float(f(opt.solution()[None])[0]))
        theirs.append(-float(f(optimize(rs, f, iterations=1).solution[None])[0]))
    mean_ours, mean_theirs = sum(ours) / 2, sum(theirs) / 2
    assert mean_ours < 0.25 * mean_theirs, f"{name}: squared distance {mean_ours:.3f} vs random {mean_theirs:.3f}"


def draws_random_numbers(name: str) -> bool:
    """Whether the optimizer's first batch depends on its seed."""
    a = make_optimizer(name, (5, 2), low=LOW, high=HIGH, seed=5, **small(name)).ask()
    b = make_optimizer(name, (5, 2), low=LOW, high=HIGH, seed=6, **small(name)).ask()
    return not torch.equal(a, b)


@pytest.mark.parametrize("name", NAMES)
def test_reinitialized_decisions_draw_fresh_numbers_and_reset_replays(name: str) -> None:
    """MPC without warm start (PlaNet's): each decision starts a new search from the running stream,
    so a stochastic optimizer never repeats its first batch; ``reset()`` replays the episode exactly."""
    from planner.mpc import MPC

    opt = make_optimizer(name, (5, 2), low=LOW, high=HIGH, seed=5, **small(name))
    mpc = MPC(opt, iterations=2, warm_start=False)
    f = sphere(torch.full((5, 2), 0.7))

    def episode() -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        firsts: list[torch.Tensor] = []
        actions = [mpc.act(f, callback=lambda i, c, r, s: firsts.append(c.clone()) if i == 0 else None)
                   for _ in range(3)]  # fmt: skip
        return firsts, actions

    firsts, actions = episode()
    if draws_random_numbers(name):
        assert not torch.equal(firsts[0], firsts[1]) and not torch.equal(firsts[1], firsts[2]), name
    else:  # a deterministic search re-initialized on the same problem asks the same again
        assert torch.equal(firsts[0], firsts[1]), name
    mpc.reset()
    again, actions_again = episode()
    assert all(torch.equal(a, b) for a, b in zip(firsts, again, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(actions, actions_again, strict=True))


@pytest.mark.parametrize("name", NAMES)
def test_nan_is_ranked_below_every_finite_return(name: str) -> None:
    """Told NaN and inf, an optimizer does exactly what it does when told a return below every finite one.

    True of every family, whether it executes a candidate or its mean: poisoned candidates get the
    weight, rank and fate of the worst (not of 0, not of the mean), so the distribution a mean-executing
    optimizer moves to is the one it would reach without them.
    """
    shape = (5, 2)
    a = make_optimizer(name, shape, low=LOW, high=HIGH, seed=4, **small(name))
    b = make_optimizer(name, shape, low=LOW, high=HIGH, seed=4, **small(name))
    f = sphere(torch.full(shape, 0.7))
    for _ in range(6):
        x = a.ask()
        assert torch.equal(x, b.ask()), f"{name}: the two searches parted"
        r = f(x)
        order = torch.argsort(r, descending=True)
        bad = order[:2] if x.shape[0] > 2 else order[:1]
        poisoned, worst = r.clone(), r.clone()
        poisoned[bad[0]], worst[bad[0]] = float("nan"), -1e9
        poisoned[bad[1:]], worst[bad[1:]] = float("inf"), -1e9
        a.tell(x, poisoned)
        b.tell(x, worst)
        assert torch.equal(a.solution(), b.solution()), f"{name}: NaN was not treated as the worst return"
        for key, value in a.state.items():  # told returns kept for logging show -inf where b was told -1e9
            value = torch.where(torch.isneginf(value), -1e9, value) if value.is_floating_point() else value
            torch.testing.assert_close(value, b.state[key], rtol=0, atol=0, msg=f"{name} state {key!r}")


@pytest.mark.parametrize("name", NAMES)
def test_thousands_of_iterations_on_a_converged_sphere_stay_finite(name: str) -> None:
    """A long policy search: 5000 iterations on a sphere, long after convergence."""
    opt = make_optimizer(name, (3,), low=LOW, high=HIGH, seed=0, **small(name, population=6, elites=2))
    f = sphere(torch.full((3,), 0.7))
    for _ in range(5000):
        x = opt.ask()
        assert torch.isfinite(x).all(), name
        opt.tell(x, f(x))
    assert torch.isfinite(opt.solution()).all() and math.isfinite(opt.best_return)
    assert all(torch.isfinite(v).all() for v in opt.state.values() if v.is_floating_point() and v.numel()), name


@pytest.mark.parametrize("name", NAMES)
def test_a_batch_with_one_finite_return_does_not_end_the_search(name: str) -> None:
    """One finite return among NaNs (a model diverging for all but one candidate): the search goes on."""
    shape = (3,)
    opt = make_optimizer(name, shape, low=LOW, high=HIGH, seed=1, **small(name))
    f = sphere(torch.full(shape, 0.1))  # away from the box's center, where the single-point methods start
    x = opt.ask()
    r = torch.full((x.shape[0],), float("nan"))
    r[0] = f(x[:1])[0]
    opt.tell(x, r)
    assert opt.best_return == float(r[0]) and torch.equal(opt.best_candidate, x[0])
    nxt = opt.ask()
    if nxt.shape[0] > 1 and draws_random_numbers(name):
        assert not (nxt == nxt[:1]).all(), f"{name}: every candidate is the one finite one (the spread collapsed)"
    optimize(opt, f, iterations=30)
    assert opt.best_return > float(r[0]), f"{name}: no progress after a batch with one finite return"
