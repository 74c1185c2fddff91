"""CMA-ES, local search, Hooke-Jeeves and Nelder-Mead: convergence, adaptation, bounds, NaN, shift.

CMA-ES is checked against the reference ``cma`` package (test-only dependency) on the same
problems with the same population, start point, step size and bounds: it must reach the same
target within a small factor of cma's evaluation count.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch
from conftest import ROOT
from torch import Tensor

from planner.optimizers.cmaes import CMAES
from planner.optimizers.hooke_jeeves import HookeJeeves
from planner.optimizers.local import LocalSearch
from planner.optimizers.nelder_mead import NelderMead

try:  # the reference package, a test extra: without it only the comparisons with it are skipped
    import cma
except ImportError:
    cma = None
needs_cma = pytest.mark.skipif(cma is None, reason="the reference `cma` package is not installed (pip install cma)")

MINE = [CMAES, LocalSearch, HookeJeeves, NelderMead]


# ----------------------------------------------------------------------------- problems (minimize f)
# The CMA-ES comparison lives in benchmarks/cmaes_vs_cma.py (which writes the committed figures); loaded by
# path, benchmarks/ being scripts, not a package.
_spec = importlib.util.spec_from_file_location("cmaes_vs_cma", ROOT / "benchmarks" / "cmaes_vs_cma.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)
ellipsoid, rosenbrock, negated, evals_ours = bench.ellipsoid, bench.rosenbrock, bench.negated, bench.evals_ours


def bowl(target: float):
    """Returns ``-‖x - target‖²`` on candidates ``[N, *shape]``."""
    return lambda x: -((x.double() - target) ** 2).flatten(1).sum(1)


def run(opt, fn, rounds: int) -> None:
    for _ in range(rounds):
        x = opt.ask()
        opt.tell(x, fn(x))


# ----------------------------------------------------------------------------- CMA-ES vs cma
@needs_cma
@pytest.mark.parametrize("name", list(bench.PROBLEMS))
def test_cmaes_matches_cma_evaluation_count(name: str) -> None:
    """Evaluations to reach f < 1e-8, summed over three seeds.

    Ours is the tutorial's CMA-ES with positive weights only, so it must be on par with cma run the
    same way (``CMA_active=False``) and within 2× of cma's default (active CMA, negative weights).
    """
    r = bench.compare(name)
    for key, values in r.items():
        assert None not in values, f"{key} did not reach 1e-8 on {name}: {values}"
    assert sum(r["ours"]) <= 1.25 * sum(r["cma_plain"]), f"{name}: {r}"
    assert sum(r["ours"]) <= 2.0 * sum(r["cma_active"]), f"{name}: {r}"


def test_cmaes_learns_the_ellipsoid_covariance():
    # Near the optimum the sampling variance should follow the inverse Hessian: 1e4 from first to last axis.
    _, opt = evals_ours(ellipsoid, 10, -2.0, 4.0, 0.3, 1, 1e-8, 20_000)
    var = opt.state["cov_diag"].double()
    ratio = float(var[0] / var[-1])
    assert 1e3 < ratio < 1e5, f"variance ratio first/last axis {ratio:.3g}, expected ~1e4"


def test_cmaes_defaults_follow_hansen():
    opt = CMAES((10,))
    assert opt.options["population"] == 4 + int(3 * math.log(10)) == 10
    assert opt.options["elites"] == 5
    assert opt.weights.sum().item() == pytest.approx(1.0)
    assert bool((opt.weights[:-1] > opt.weights[1:]).all())
    assert opt.mueff == pytest.approx(float(opt.weights.sum() ** 2 / (opt.weights**2).sum()))
    assert opt.ask().shape == (10, 10)
    assert opt.state["cov_diag"] == pytest.approx(torch.full((10,), 0.3**2))  # isotropic, half-width 1
    with pytest.raises(ValueError, match="sigma0"):
        CMAES((3,), sigma0=0.0)
    with pytest.raises(ValueError, match="population"):
        CMAES((3,), population=1)


def test_cmaes_clipped_candidates_drive_it_to_a_corner():
    # The optimum (2, 2, 2) lies outside the box [-1, 1]^3: asked points stay inside, the mean goes to the corner.
    opt = CMAES((3,), seed=0)
    fn = bowl(2.0)
    for _ in range(150):
        x = opt.ask()
        assert bool((x >= -1).all() and (x <= 1).all())
        opt.tell(x, fn(x))
    assert torch.allclose(opt.solution(), torch.ones(3), atol=1e-3)
    assert all(bool(torch.isfinite(v).all()) for v in opt.state.values())


def test_cmaes_shift_moves_mean_and_resets_the_tail():
    opt = CMAES((4, 2), seed=0, sigma0=0.3)
    run(opt, bowl(0.5), 40)
    before, sigma = opt.solution(), float(opt.state["sigma"])
    opt.shift(1)
    after = opt.solution()
    assert torch.equal(after[:3], before[1:])
    assert torch.equal(after[3], torch.zeros(2))
    tail_var = opt.state["cov_diag"][3]
    assert tail_var == pytest.approx(torch.full((2,), 0.3**2), rel=1e-4), "tail should get the initial variance"
    assert float(opt.state["sigma"]) == pytest.approx(sigma)
    assert bool((opt.p_sigma == 0).all())
    assert bool((opt.p_c.view(4, 2)[3] == 0).all())
    run(opt, bowl(0.5), 5)  # still a working search afterwards
    assert torch.isfinite(opt.solution()).all()


# ----------------------------------------------------------------------------- Nelder-Mead
def test_nelder_mead_converges_on_rosenbrock_2d():
    opt = NelderMead((2,), low=-2.0, high=2.0)
    run(opt, negated(rosenbrock), 400)
    assert torch.allclose(opt.solution().double(), torch.ones(2, dtype=torch.float64), atol=1e-6), opt.solution()


def reference_nelder_mead(f, simplex: np.ndarray, iterations: int) -> np.ndarray:
    """Textbook sequential Nelder-Mead (Lagarias et al. 1998) *minimizing* f, one point at a time.

    Points and values are rounded to float32 as the optimizer's candidates and returns are, so both
    compare the same numbers.
    """
    rnd = lambda p: p.astype(np.float32).astype(np.float64)  # noqa: E731
    f32 = f
    f = lambda p: np.float32(f32(p))  # noqa: E731
    verts = [rnd(v) for v in simplex]
    vals = [float(f(v)) for v in verts]
    for _ in range(iterations):
        order = sorted(range(len(verts)), key=lambda i: vals[i])  # stable: ties keep their order
        verts, vals = [verts[i] for i in order], [vals[i] for i in order]
        c = np.mean(verts[:-1], axis=0)
        reflected = c + (c - verts[-1])  # expansion and outside contraction start from the unrounded point
        xr = rnd(reflected)
        fr = float(f(xr))
        if fr < vals[0]:
            xe = rnd(c + 2 * (reflected - c))
            fe = float(f(xe))
            verts[-1], vals[-1] = (xe, fe) if fe < fr else (xr, fr)
            continue
        if fr < vals[-2]:
            verts[-1], vals[-1] = xr, fr
            continue
        if fr < vals[-1]:
            xc = rnd(c + 0.5 * (reflected - c))
            fc = float(f(xc))
            if fc <= fr:
                verts[-1], vals[-1] = xc, fc
                continue
        else:
            xc = rnd(c - 0.5 * (c - verts[-1]))
            fc = float(f(xc))
            if fc < vals[-1]:
                verts[-1], vals[-1] = xc, fc
                continue
        for i in range(1, len(verts)):
            verts[i] = rnd(verts[0] + 0.5 * (verts[i] - verts[0]))
            vals[i] = float(f(verts[i]))
    order = sorted(range(len(verts)), key=lambda i: vals[i])
    return np.array([verts[i] for i in order])


def test_batched_nelder_mead_follows_sequential_nelder_mead():
    opt = NelderMead((2,), low=-2.0, high=2.0)
    start = opt.state["simplex"].double().numpy()
    fn = negated(rosenbrock)
    steps = 0
    while steps < 80:
        steps += opt.phase == "step"
        x = opt.ask()
        opt.tell(x, fn(x))
    while opt.phase == "shrink":  # finish the last iteration's shrink
        x = opt.ask()
        opt.tell(x, fn(x))
    expected = reference_nelder_mead(rosenbrock, start, 80)
    np.testing.assert_array_equal(opt.state["simplex"].double().numpy(), expected)


def test_nelder_mead_phases_and_batch_sizes():
    opt = NelderMead((3,))
    fn = bowl(0.2)
    sizes = []
    for _ in range(30):
        phase = opt.phase
        x = opt.ask()
        assert torch.equal(x, opt.ask()), "ask must not change the state"
        sizes.append((phase, x.shape[0]))
        opt.tell(x, fn(x))
    assert sizes[0] == ("init", 4)
    assert {s for p, s in sizes if p == "step"} == {4} and {s for p, s in sizes if p == "shrink"} <= {3}
    values = opt.state["returns"]
    assert bool((values[:-1] >= values[1:]).all()), "vertices are kept best first"
    with pytest.raises(ValueError, match="takes the"):
        opt.tell(torch.zeros(7, 3), torch.zeros(7))
    with pytest.warns(UserWarning, match="stall"):
        NelderMead((4, 4))


# ----------------------------------------------------------------------------- Hooke-Jeeves
def test_hooke_jeeves_converges_on_bowl_with_2d_points_per_sweep():
    opt = HookeJeeves((4,), seed=0)
    fn = bowl(0.3)
    sizes = []
    for _ in range(80):
        x = opt.ask()
        sizes.append(x.shape[0])
        opt.tell(x, fn(x))
    assert sizes[0] == 2 * 4 + 1, "the first sweep also evaluates the starting point"
    assert set(sizes[1:]) == {2 * 4}
    assert torch.allclose(opt.solution(), torch.full((4,), 0.3), atol=1e-4), opt.solution()


def test_hooke_jeeves_halves_step_only_on_failure():
    opt = HookeJeeves((2,), step=0.5)
    run(opt, bowl(0.0), 3)  # optimum at the start: every sweep fails
    assert float(opt.state["step"]) == pytest.approx(0.5 * 0.5**3)
    opt = HookeJeeves((2,), step=0.5)
    run(opt, bowl(0.9), 1)  # far optimum: the first sweep moves, step unchanged
    assert float(opt.state["step"]) == 0.5
    assert torch.equal(opt.solution(), torch.tensor([0.5, 0.0]))
    with pytest.raises(ValueError, match="population"):
        HookeJeeves((2,), population=4)


# ----------------------------------------------------------------------------- local search
def test_local_search_converges_on_bowl():
    opt = LocalSearch((5,), seed=0)
    run(opt, bowl(-0.4), 150)
    assert torch.allclose(opt.solution(), torch.full((5,), -0.4), atol=1e-3), opt.solution()


def test_local_search_step_shrinks_on_stall_and_grows_on_success():
    opt = LocalSearch((3,), seed=0, sigma=0.2, shrink=0.5, grow=1.5)
    run(opt, bowl(0.0), 4)  # the start is the optimum: nothing improves
    assert float(opt.state["step"]) == pytest.approx(0.2 * 0.5**4)
    assert torch.equal(opt.solution(), torch.zeros(3))
    opt = LocalSearch((3,), seed=0, sigma=0.01, min_sigma=1e-3)
    fn = bowl(0.8)
    for _ in range(4):  # small steps towards a far optimum: every round improves
        before = opt.solution()
        x = opt.ask()
        opt.tell(x, fn(x))
        assert not torch.equal(opt.solution(), before)
    assert float(opt.state["step"]) == pytest.approx(0.01 * 1.5**4)
    opt = LocalSearch((3,), seed=0, sigma=1e-3, min_sigma=1e-3)
    run(opt, bowl(0.0), 3)
    assert float(opt.state["step"]) == pytest.approx(1e-3), "min_sigma is a floor"
    with pytest.raises(ValueError, match="shrink"):
        LocalSearch((3,), shrink=1.5)


# ----------------------------------------------------------------------------- shared behaviour
def nan_right_half(x: Tensor) -> Tensor:
    """A bowl peaked at 0.8 in every coordinate whose returns are NaN where x_0 > 0.5."""
    r = bowl(0.8)(x)
    r[x[:, 0] > 0.5] = math.nan
    return r


@pytest.mark.parametrize("cls", MINE, ids=lambda c: c.name)
def test_nan_returns_are_never_the_solution(cls):
    opt = cls((2,), seed=3)
    told = []
    for _ in range(60):
        x = opt.ask()
        r = nan_right_half(x)
        told.append((x, r))
        opt.tell(x, r)
    sol = opt.solution()
    assert float(sol[0]) <= 0.5 + 1e-6, f"{cls.name} ended in the NaN region: {sol}"
    assert math.isfinite(opt.best_return)
    for x, r in told:  # the solution is not a point that was scored NaN
        assert not any(torch.equal(sol, xi) for xi in x[torch.isnan(r)])


@pytest.mark.parametrize("cls", MINE, ids=lambda c: c.name)
def test_bounds_seed_and_inputs(cls):
    low, high = torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([0.0, 1.0, 3.0])
    fn = bowl(5.0)  # optimum outside the box pushes every method against it
    a, b = cls((3,), low=low, high=high, seed=7), cls((3,), low=low, high=high, seed=7)
    for _ in range(25):
        xa, xb = a.ask(), b.ask()
        assert torch.equal(xa, xb), "same seed, same candidates"
        assert bool((xa >= low).all() and (xa <= high).all())
        r = fn(xa)
        xa_copy, r_copy = xa.clone(), r.clone()
        a.tell(xa, r)
        b.tell(xb, fn(xb))
        assert torch.equal(xa, xa_copy) and torch.equal(r, r_copy), "tell must not modify its inputs"
    sol = a.solution()
    assert bool((sol >= low).all() and (sol <= high).all())
    assert torch.equal(sol, b.solution())
    a.reset()
    assert torch.equal(a.ask(), cls((3,), low=low, high=high, seed=7).ask()), "reset returns to the start"


@pytest.mark.parametrize("cls", MINE, ids=lambda c: c.name)
def test_shift_moves_the_plan_along_time(cls):
    opt = cls((3, 2), seed=0)
    run(opt, bowl(0.4), 60)
    before = opt.solution()
    opt.shift(1)
    after = opt.solution()
    assert torch.equal(after[:2], before[1:]) and torch.equal(after[2], torch.zeros(2))
    assert opt.best_candidate is None
    run(opt, bowl(0.4), 60)
    assert float((opt.solution() - 0.4).abs().max()) < 0.05, f"{cls.name} after shift: {opt.solution()}"


@pytest.mark.parametrize(
    ("cls", "keys"),
    [
        (CMAES, {"mean": (2, 3), "sigma": (), "cov_diag": (2, 3)}),
        (LocalSearch, {"incumbent": (2, 3), "step": ()}),
        (HookeJeeves, {"incumbent": (2, 3), "step": ()}),
        (NelderMead, {"simplex": (7, 2, 3), "returns": (7,)}),
    ],
    ids=lambda v: v.name if isinstance(v, type) else "",
)
def test_state_shapes_and_copies(cls, keys):
    opt = cls((2, 3), seed=0)
    run(opt, bowl(0.1), 3)
    state = opt.state
    assert {k: tuple(v.shape) for k, v in state.items()} == keys
    for v in state.values():
        v.fill_(123.0)
    assert not any(bool((v == 123.0).all()) for v in opt.state.values() if v.numel() > 1), "state must be a copy"
