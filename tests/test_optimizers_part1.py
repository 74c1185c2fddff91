"""What each of random shooting, CEM, iCEM, MPPI, GA, rank ES and OpenAI ES promises beyond the contract."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from planner import make_optimizer, optimize
from planner.optimizers.es import rank_weights
from planner.optimizers.icem import colored_noise
from planner.optimizers.mppi import mppi_weights
from planner.optimizers.openai_es import centered_ranks


def sphere(target: torch.Tensor):
    return lambda x: -((x - target) ** 2).flatten(1).sum(1)


# ----------------------------------------------------------------- random shooting
def test_random_shooting_is_uniform_and_keeps_the_best() -> None:
    opt = make_optimizer("random", (4, 2), low=-0.5, high=2.0, seed=0, population=4000)
    assert torch.equal(opt.solution(), torch.full((4, 2), 0.75))  # the center before anything is told
    x = opt.ask()
    assert abs(float(x.mean()) - 0.75) < 0.02 and abs(float(x.var()) - 2.5**2 / 12) < 0.02
    r = sphere(torch.full((4, 2), 1.0))(x)
    opt.tell(x, r)
    assert torch.equal(opt.solution(), x[int(torch.argmax(r))])


# ----------------------------------------------------------------- GA
def test_ga_generation_best_is_monotone_and_the_best_is_carried() -> None:
    target = torch.linspace(-0.4, 0.9, 8)
    opt = make_optimizer("ga", (8,), low=-0.5, high=1.0, seed=3, population=30, elites=6, mutation=0.3)
    f = sphere(target)
    bests = []
    for _ in range(15):
        x = opt.ask()
        r = f(x)
        bests.append(float(r.max()))
        opt.tell(x, r)
        assert torch.equal(opt.ask()[0], opt.best_candidate)  # elitism: the best joins the next population
    assert all(b >= a for a, b in zip(bests, bests[1:], strict=False)), bests
    assert bests[-1] > bests[0]
    assert opt.state["population"].shape == (30, 8) and opt.state["returns"].shape == (30,)


def test_ga_children_come_from_elites() -> None:
    """With no mutation every child's components come from the elites."""
    opt = make_optimizer("ga", (6,), seed=0, population=20, elites=2, mutation=0.0)
    x = opt.ask()
    r = torch.arange(20.0)
    opt.tell(x, r)
    parents = x[[19, 18]]  # [2, 6]
    children = opt.ask()
    assert ((children[:, None, :] == parents[None]).any(1)).all()


def test_ga_breeds_only_from_finite_parents_while_any_exist() -> None:
    """Fewer finite returns than elites: the -inf candidates are never parents; the solution is finite."""
    opt = make_optimizer("ga", (6,), seed=0, population=20, elites=5, mutation=0.0)
    x = opt.ask()
    r = torch.full((20,), float("nan"))
    r[7] = 1.0
    opt.tell(x, r)
    assert (opt.ask() == x[7]).all()  # every child of the one finite parent, with no mutation
    assert torch.equal(opt.solution(), x[7]) and opt.best_return == 1.0


# ----------------------------------------------------------------- rank ES
@pytest.mark.parametrize("n", [1, 2, 7, 10, 100])
def test_rank_weights_match_the_formula(n: int) -> None:
    ranks = np.arange(1, n + 1)
    raw = np.maximum(0.0, np.log(n / 2 + 1) - np.log(ranks))
    expected = raw / raw.sum()
    w = rank_weights(n)
    np.testing.assert_allclose(w.numpy(), expected, rtol=1e-6, atol=1e-8)
    assert math.isclose(float(w.sum()), 1.0, rel_tol=1e-6)
    assert (w[ranks > n / 2 + 1 - 1e-9] == 0).all()  # only the better half counts


def test_rank_es_mean_moves_to_the_rank_weighted_mean() -> None:
    """With lr = 1 the new mean is Σ wᵢ xᵢ over the candidates ranked by return."""
    opt = make_optimizer("es", (3,), low=-2.0, high=2.0, seed=0, population=6, lr=1.0)
    x = opt.ask()
    assert torch.allclose(x[:3] + x[3:], 2 * opt.state["mean"])  # mirrored pairs
    r = torch.tensor([0.3, -1.0, 2.0, 0.1, float("nan"), 0.5])
    opt.tell(x, r)
    order = torch.tensor([2, 5, 0, 3, 1, 4])  # best first; NaN last
    expected = (rank_weights(6)[:, None] * x[order]).sum(0)
    assert torch.allclose(opt.state["mean"], expected, atol=1e-6)


def test_rank_es_odd_population_is_refused() -> None:
    with pytest.raises(ValueError, match="population"):
        make_optimizer("es", (3,), population=7)


# ----------------------------------------------------------------- OpenAI ES
def test_centered_ranks_share_ties() -> None:
    r = centered_ranks(torch.tensor([3.0, 1.0, 3.0, -math.inf, 2.0]))
    assert torch.allclose(r, torch.tensor([0.375, -0.25, 0.375, -0.5, 0.0]))


@pytest.mark.parametrize("normalize", ["rank", "none"])
def test_openai_es_equal_pairs_contribute_nothing(normalize: str) -> None:
    opt = make_optimizer("openai-es", (4, 2), low=-0.5, high=2.0, seed=1, population=8, normalize=normalize)
    before = opt.state["mean"]
    x = opt.ask()
    pair_returns = torch.tensor([1.0, -3.0, 7.0, float("nan")])
    opt.tell(x, torch.cat([pair_returns, pair_returns]))
    assert torch.equal(opt.state["mean"], before)


@pytest.mark.parametrize("normalize", ["rank", "none"])
def test_openai_es_only_the_unequal_pair_moves_the_mean(normalize: str) -> None:
    sigma, lr, n = 0.2, 0.05, 8
    opt = make_optimizer(
        "openai-es", (3,), low=-0.5, high=2.0, seed=2, population=n, sigma=sigma, lr=lr, normalize=normalize
    )
    before = opt.state["mean"]
    x = opt.ask()
    plus = torch.tensor([1.0, 2.0, 5.0, 3.0])
    minus = plus.clone()
    minus[2] = 4.0  # only pair 2 differs
    r = torch.cat([plus, minus])
    opt.tell(x, r)
    half = opt.half_width
    eps = (x[2] - x[6]) / (2 * sigma * half)  # the pair's noise in half-width units
    rn = centered_ranks(r) if normalize == "rank" else r
    expected = before + half * lr / (n * sigma) * (rn[2] - rn[6]) * eps
    assert torch.allclose(opt.state["mean"], expected, atol=1e-6)
    assert not torch.allclose(opt.state["mean"], before)


# ----------------------------------------------------------------- MPPI
def test_mppi_weights_are_overflow_free() -> None:
    r = torch.tensor([1e30, 3e30, -2e30, float("-inf"), 3e30 - 1e24])
    w = mppi_weights(r, temperature=0.5)
    assert torch.isfinite(w).all() and math.isclose(float(w.sum()), 1.0, rel_tol=1e-6)
    assert w[3] == 0 and w[2] == 0 and w[1] > 0
    small = torch.tensor([0.0, 1.0, 2.0])
    assert torch.allclose(mppi_weights(small, 0.5), torch.softmax(small / 0.5, 0))


def test_mppi_update_with_huge_returns_stays_finite() -> None:
    opt = make_optimizer("mppi", (5, 2), seed=0, population=32, elites=8)
    for _ in range(3):
        x = opt.ask()
        r = 1e30 * (1 + x.flatten(1).sum(1))
        r[0] = float("nan")
        opt.tell(x, r)
        state = opt.state
        assert torch.isfinite(state["mean"]).all() and torch.isfinite(state["std"]).all()
        assert (state["std"] >= 0.05 - 1e-7).all()  # min_std
    assert float(opt.state["mean"].mean()) > 0.3  # it moved toward the higher returns


def test_mppi_low_temperature_is_the_best_elite() -> None:
    opt = make_optimizer("mppi", (3,), seed=0, population=16, elites=4, temperature=1e-6, min_std=0.0)
    x = opt.ask()
    r = -((x - 0.2) ** 2).sum(1)
    opt.tell(x, r)
    assert torch.allclose(opt.state["mean"], x[int(torch.argmax(r))])


# ----------------------------------------------------------------- iCEM
def low_power_fraction(noise: torch.Tensor) -> float:
    """Fraction of the power in the lowest quarter of the frequencies along axis 1."""
    psd = torch.fft.rfft(noise, dim=1).abs().pow(2).mean(dim=(0, 2))
    return float(psd[: psd.shape[0] // 4].sum() / psd.sum())


def test_colored_noise_has_more_low_frequency_power_for_higher_beta() -> None:
    g = torch.Generator().manual_seed(0)
    white = colored_noise(4000, (32, 2), 0.0, g)
    red = colored_noise(4000, (32, 2), 2.0, g)
    assert white.shape == red.shape == (4000, 32, 2)
    for noise in (white, red):  # unit variance per entry either way
        assert torch.allclose(noise.var(0), torch.ones(32, 2), atol=0.12)
    assert low_power_fraction(red) > 2 * low_power_fraction(white)
    assert 0.2 < low_power_fraction(white) < 0.35  # flat: about its share of the frequencies
    for t in (1, 2, 3, 5):  # odd, even and degenerate lengths
        assert colored_noise(10, (t, 3), 2.5, g).shape == (10, t, 3)


def test_icem_population_decays_to_the_floor_and_adds_the_mean_last() -> None:
    iterations = 8
    opt = make_optimizer(
        "icem", (6, 2), seed=0, population=100, elites=10, iterations=iterations, decay=1.25, keep_elites=0.3
    )
    f = sphere(torch.full((6, 2), 0.3))
    sizes, elites = [], opt.state["elites"]
    for i in range(iterations):
        mean = opt.state["mean"]
        x = opt.ask()
        sizes.append(x.shape[0])
        has_mean = bool((x == mean).flatten(1).all(1).any())
        assert has_mean == (i == iterations - 1), f"iteration {i}: mean included {has_mean}"
        if i > 0:  # 30% of the last elites are asked again
            kept = elites[:3]
            assert (x[:, None] == kept[None]).flatten(2).all(2).any(0).all()
        opt.tell(x, f(x))
        elites = opt.state["elites"]
    assert sizes == [max(int(100 / 1.25**i), 20) for i in range(iterations)]
    assert sizes[-1] == 20 and sizes[0] == 100
    # Far past the float range of decay^i (a long policy search) the floor holds, without overflow.
    assert opt.population_at(10_000) == 20 and opt.population_at(10**9) == 20


def test_icem_shifts_its_elites_and_mean_at_warm_start() -> None:
    opt = make_optimizer("icem", (5, 2), seed=1, population=40, elites=5)
    optimize(opt, sphere(torch.linspace(-0.8, 0.8, 10).reshape(5, 2)))
    elites, mean = opt.state["elites"], opt.state["mean"]
    opt.shift(1)
    assert torch.equal(opt.state["mean"][:4], mean[1:]) and torch.equal(opt.state["mean"][4], torch.zeros(2))
    assert torch.allclose(opt.state["std"], torch.full((5, 2), 0.5))  # std re-initialized
    shifted = opt.state["elites"]
    assert torch.equal(shifted[:, :4], elites[:, 1:])
    x = opt.ask()
    assert x.shape[0] == 40  # the schedule restarted
    kept = shifted[:1]  # int(0.3 * 5) = 1 elite is carried
    assert (x == kept).flatten(1).all(1).any()


def test_icem_executes_the_best_and_flat_shapes_use_white_noise() -> None:
    opt = make_optimizer("icem", (4,), seed=0, population=50, elites=5, beta=2.0)
    result = optimize(opt, sphere(torch.full((4,), 0.4)))
    assert torch.equal(result.solution, result.best_candidate)
    noise = opt.noise(5000)
    assert noise.shape == (5000, 4)
    corr = torch.corrcoef(noise.T)
    assert (corr - torch.eye(4)).abs().max() < 0.06  # entries independent: white


# ----------------------------------------------------------------- CEM
def test_cem_refits_to_the_elites() -> None:
    opt = make_optimizer("cem", (3, 2), seed=0, population=50, elites=7, alpha=0.0)
    x = opt.ask()
    r = -((x - 0.3) ** 2).flatten(1).sum(1)
    opt.tell(x, r)
    top = x[torch.topk(r, 7).indices]
    assert torch.allclose(opt.state["mean"], top.mean(0), atol=1e-6)
    assert torch.allclose(opt.state["std"], top.std(0, correction=0), atol=1e-6)
    assert torch.equal(opt.solution(), opt.clip(opt.state["mean"]))


def test_cem_smoothing_and_min_std() -> None:
    opt = make_optimizer("cem", (3,), low=-0.5, high=2.0, seed=0, population=10, elites=3, alpha=0.5, min_std=0.2)
    old_mean, old_std = opt.state["mean"], opt.state["std"]
    x = torch.full((10, 3), 1.5)  # identical elites: fitted std 0
    opt.tell(x, torch.arange(10.0))
    assert torch.allclose(opt.state["mean"], 0.5 * old_mean + 0.5 * 1.5)
    assert torch.allclose(opt.state["std"], 0.5 * old_std)
    for _ in range(5):
        opt.tell(x, torch.arange(10.0))
    assert torch.allclose(opt.state["std"], torch.full((3,), 0.2 * 1.25))  # floor: min_std × half width


def test_cem_ignores_non_finite_elites_and_can_execute_the_best() -> None:
    opt = make_optimizer("cem", (2,), seed=0, population=6, elites=3, execute="best")
    x = opt.ask()
    r = torch.tensor([float("nan"), float("inf"), 1.0, 0.5, float("-inf"), float("nan")])  # 2 finite < 3 elites
    opt.tell(x, r)
    assert torch.allclose(opt.state["mean"], x[[2, 3]].mean(0))  # only finite elites
    assert torch.equal(opt.solution(), x[2])


def test_gaussian_options_are_checked() -> None:
    for name, bad in [("cem", {"execute": "median"}), ("icem", {"beta": -1.0}), ("mppi", {"temperature": 0.0})]:
        with pytest.raises(ValueError, match=next(iter(bad))):
            make_optimizer(name, (3,), **bad)
