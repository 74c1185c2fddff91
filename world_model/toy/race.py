"""The policy-search race as a library: every optimizer on 2-D terrains (or the LQR toy) at an equal evaluation budget.

``race(terrain, names, seeds, budget)`` and ``lqr_race(...)`` return plain dicts (``scripts/race.py`` writes
them to results.json); ``terrain_table`` and ``lqr_table`` render them as Markdown. A run repeats ask →
evaluate → tell while the next batch fits in the budget (``run_budget``).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

import planner
from world_model.toy.terrains import Terrain
from world_model.toy.worlds import LinearQuadratic

if TYPE_CHECKING:
    from tqdm import tqdm

#: ``callback(terrain, optimizer, seed, iteration, candidates [N, *shape], returns [N], state)`` after every
#: told batch of every run of the race (the hook its recording attaches to).
RaceCallback = Callable[[str, str, int, int, Any, Any, Mapping[str, Any]], None]


#: Options per optimizer for the 2-D race. Small populations suit two dimensions: the Gaussian
#: and population methods get 50 candidates (10 elites) or 20 (ES pairs) so a 2000-evaluation
#: budget is 40–100 iterations; CMA-ES keeps its own λ = 4 + ⌊3 ln 2⌋ = 6; the single-point
#: methods (local, Hooke-Jeeves, Nelder-Mead) start at the box's center with steps of a quarter
#: to a half of the half width. Step sizes are fractions of the half width throughout.
OPTIONS_2D: dict[str, dict[str, Any]] = {
    "random": {"population": 50},
    "cem": {"population": 50, "elites": 10},
    "icem": {"population": 50, "elites": 10},
    "mppi": {"population": 50, "elites": 10, "temperature": 0.5},
    "ga": {"population": 50, "elites": 10},
    "es": {"population": 20},
    "openai-es": {"population": 20, "sigma": 0.1, "lr": 0.1},
    "cmaes": {"sigma0": 0.3},
    "local": {"population": 10, "sigma": 0.25},
    "hooke-jeeves": {"step": 0.5},
    "nelder-mead": {"size": 0.5},
}

#: Options per optimizer for the LQR sequence (H × 1 dimensions): populations of 100 (10
#: elites) for the sampling methods, 20 for ES, each family's own defaults otherwise.
OPTIONS_LQR: dict[str, dict[str, Any]] = {
    "random": {"population": 100},
    "cem": {"population": 100, "elites": 10},
    "icem": {"population": 100, "elites": 10},
    "mppi": {"population": 100, "elites": 10},
    "ga": {"population": 100, "elites": 20},
    "es": {"population": 20},
    "openai-es": {"population": 20},
    "cmaes": {},
    "local": {"population": 10},
    "hooke-jeeves": {},
    "nelder-mead": {},
}



def run_budget(
    opt: planner.Optimizer,
    evaluate: Callable[[Tensor], Tensor],
    budget: int,
    hit: Callable[[Tensor, Tensor], Tensor],
    on_batch: Callable[[int, Tensor, Tensor], None] | None = None,
) -> dict[str, Any]:
    """Ask/tell while the next batch fits in ``budget``; track the best-so-far candidate by candidate.

    ``hit(candidates, returns) -> [N] bool`` says which candidates count as reaching the target;
    ``first_hit`` is the number of evaluations after which the best-so-far candidate first did
    (None if never). Returns the evaluations spent, ``first_hit``, and the best-so-far.
    """
    spent, iteration, best, best_hit, first_hit = 0, 0, -math.inf, False, None
    best_candidate: Tensor | None = None
    while True:
        candidates = opt.ask()
        n = candidates.shape[0]
        if spent + n > budget:
            break
        with torch.no_grad():
            returns = evaluate(candidates)
        opt.tell(candidates, returns)
        finite = torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -math.inf))
        hits = hit(candidates, returns)
        if first_hit is None:
            # The best-so-far after each candidate: the batch's running best where it beats the prior best.
            run_value, run_index = torch.cummax(finite, 0)
            now = torch.where(run_value > best, hits[run_index], torch.tensor(best_hit))
            if now.any():
                first_hit = spent + int(torch.argmax(now.int())) + 1
        top = int(torch.argmax(finite))
        if finite[top] > best:
            best, best_hit, best_candidate = float(finite[top]), bool(hits[top]), candidates[top].clone()
        spent += n
        if on_batch is not None:
            on_batch(iteration, candidates, returns)
        iteration += 1
    return {"evaluations": spent, "iterations": iteration, "first_hit": first_hit,
            "best_return": best, "best_candidate": best_candidate}


def race(
    terrain: Terrain,
    names: list[str],
    seeds: int,
    budget: int,
    callback: RaceCallback | None = None,
    progress: tqdm | None = None,
) -> dict[str, Any]:
    """Every optimizer in ``names`` on ``terrain`` for ``seeds`` seeds; per-run records and a summary per optimizer."""
    runs: list[dict[str, Any]] = []
    for name in names:
        for seed in range(seeds):
            opt = planner.make_optimizer(name, shape=terrain.shape, low=terrain.low, high=terrain.high, seed=seed,
                                         **OPTIONS_2D.get(name, {}))
            hook = None
            if callback is not None:
                def hook(i: int, c: Tensor, r: Tensor, _n: str = name, _s: int = seed, _o: Any = opt) -> None:
                    callback(terrain.name, _n, _s, i, c, r, _o.state)
            out = run_budget(opt, terrain.evaluate, budget, lambda c, r: terrain.success(c), hook)
            solution = opt.solution()
            runs.append({
                "optimizer": name,
                "seed": seed,
                "evaluations": out["evaluations"],
                "iterations": out["iterations"],
                "solution": solution.tolist(),
                "final_return": float(terrain.evaluate(solution[None])[0]),
                "final_distance": float(terrain.distance(solution)),
                "success": bool(terrain.success(solution)),
                "best_return": out["best_return"],
                "best_candidate": None if out["best_candidate"] is None else out["best_candidate"].tolist(),
                # On rugged terrain a best-so-far can enter the disk and later leave it for a better local optimum.
                "best_success": out["best_candidate"] is not None and bool(terrain.success(out["best_candidate"])),
                "first_hit": out["first_hit"],
            })
            if progress is not None:
                progress.update(1)
    summary = summarize(runs, names, lambda mine, hits: {
        "success_rate": sum(r["success"] for r in mine) / len(mine),
        "reached": len(hits),
        "median_evaluations_to_basin": statistics.median(hits) if hits else None,
        "mean_final_return": statistics.fmean(r["final_return"] for r in mine),
    })
    return {
        "terrain": terrain.name,
        "optimum": list(terrain.optimum),
        "optimum_value": terrain.optimum_value,
        "radius": terrain.radius,
        "bounds": [terrain.low, terrain.high],
        "options": {n: OPTIONS_2D.get(n, {}) for n in names},
        "summary": summary,
        "runs": runs,
    }


def lqr_race(names: list[str], seeds: int, budget: int, horizon: int, tolerance: float = 0.05,
             progress: tqdm | None = None) -> dict[str, Any]:
    """Evaluations each optimizer's best-so-far needs to come within ``tolerance`` of the LQR optimum's cost."""
    world = LinearQuadratic()
    runs: list[dict[str, Any]] = []
    for seed in range(seeds):
        x0 = world.reset(seed)
        optimum = float(world.optimal_cost(x0, horizon))
        evaluator = world.evaluator(x0, horizon)
        for name in names:
            opt = planner.make_optimizer(name, shape=evaluator.shape, low=world.action_low, high=world.action_high,
                                         seed=seed, **OPTIONS_LQR.get(name, {}))
            within = (1 + tolerance) * optimum
            out = run_budget(opt, evaluator.evaluate, budget, lambda c, r, w=within: -r <= w)
            # The exact (float64) cost of the best candidate, not its float32 return.
            best_cost = float(world.cost(x0, out["best_candidate"])) if out["best_candidate"] is not None else math.inf
            runs.append({"optimizer": name, "seed": seed, "x0": x0.tolist(), "optimal_cost": optimum,
                         "best_cost": best_cost, "gap": best_cost / optimum - 1,
                         "evaluations": out["evaluations"], "first_hit": out["first_hit"]})
            if progress is not None:
                progress.update(1)
    summary = summarize(runs, names, lambda mine, hits: {
        "reached": len(hits),
        "median_evaluations_to_tolerance": statistics.median(hits) if hits else None,
        "median_final_gap": statistics.median(r["gap"] for r in mine),
    })
    return {"horizon": horizon, "tolerance": tolerance, "budget": budget,
            "options": {n: OPTIONS_LQR.get(n, {}) for n in names}, "summary": summary, "runs": runs}


def summarize(runs: list[dict[str, Any]], names: list[str],
              row: Callable[[list[dict[str, Any]], list[int]], dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary row per optimizer in ``names``: ``{"optimizer": name, **row(its runs, their first hits)}``
    (the evaluations at which each run that reached the target first did; runs that never did are left out)."""
    summary = []
    for name in names:
        mine = [r for r in runs if r["optimizer"] == name]
        hits = [r["first_hit"] for r in mine if r["first_hit"] is not None]
        summary.append({"optimizer": name, **row(mine, hits)})
    return summary


def _number(x: float | None, digits: int = 0) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def terrain_table(result: dict[str, Any], seeds: int) -> str:
    lines = [f"### {result['terrain']} (optimum {result['optimum']}, success radius {result['radius']})", "",
             "| optimizer | success | reached | median evals to basin | mean final return |",
             "|---|---:|---:|---:|---:|"]
    for s in result["summary"]:
        lines.append(f"| {s['optimizer']} | {s['success_rate']:.0%} | {s['reached']}/{seeds} | "
                     f"{_number(s['median_evaluations_to_basin'])} | {s['mean_final_return']:.4g} |")
    return "\n".join(lines)


def lqr_table(result: dict[str, Any], seeds: int) -> str:
    lines = [f"### LQR toy, H={result['horizon']}: evaluations to within {result['tolerance']:.0%} of the Riccati "
             f"optimum (budget {result['budget']})", "",
             "| optimizer | reached | median evals to 5% | median final gap |", "|---|---:|---:|---:|"]
    for s in result["summary"]:
        lines.append(f"| {s['optimizer']} | {s['reached']}/{seeds} | {_number(s['median_evaluations_to_tolerance'])} "
                     f"| {s['median_final_gap']:.2%} |")
    return "\n".join(lines)
