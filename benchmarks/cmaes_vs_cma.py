"""Our CMA-ES against the reference ``cma`` package: evaluations to reach f < 1e-8 from the box's center.

    python benchmarks/cmaes_vs_cma.py --out benchmarks/cmaes-vs-cma.json      (needs the test extra: cma)

Same problems, population, start point, step size (sigma0 = 0.3 of the half width) and bounds, seeds
1, 2, 3; ``cma`` both as ours works (``CMA_active=False``, positive weights only) and by default
(active CMA). ``tests/test_optimizers_part2.py`` runs the same comparison (``compare``) and asserts
the ratios.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data import atomic
from planner.optimizers.cmaes import CMAES

TARGET, BUDGET, SIGMA0, SEEDS = 1e-8, 20_000, 0.3, (1, 2, 3)


def ellipsoid(x: np.ndarray) -> np.ndarray:
    """Axis-parallel ellipsoid with condition number 1e4, ``[..., d] -> [...]``."""
    d = x.shape[-1]
    return (1e4 ** (np.arange(d) / (d - 1)) * x**2).sum(-1)


def rosenbrock(x: np.ndarray) -> np.ndarray:
    return (100 * (x[..., 1:] - x[..., :-1] ** 2) ** 2 + (1 - x[..., :-1]) ** 2).sum(-1)


#: name -> (f, dimension, low, high); the box centers (1 and 0) are not the optima (0 and 1).
PROBLEMS = {"ellipsoid-10d": (ellipsoid, 10, -2.0, 4.0), "rosenbrock-5d": (rosenbrock, 5, -3.0, 3.0)}


def negated(f: Any) -> Any:
    """The maximization objective ``-f`` on candidates ``[N, d]`` (evaluated in float64)."""
    return lambda x: torch.as_tensor(-f(x.double().numpy()))


def evals_ours(f: Any, d: int, low: float, high: float, sigma0: float, seed: int, target: float, budget: int
               ) -> tuple[int | None, CMAES]:  # fmt: skip
    """Evaluations our CMA-ES needs to reach ``f < target`` (None: not within ``budget``), and the optimizer."""
    opt = CMAES((d,), low=low, high=high, seed=seed, sigma0=sigma0)
    while opt.evaluations < budget:
        x = opt.ask()
        values = f(x.double().numpy())
        opt.tell(x, torch.as_tensor(-values))
        if values.min() < target:
            return opt.evaluations, opt
    return None, opt


def evals_cma(f: Any, d: int, low: float, high: float, sigma0: float, seed: int, target: float, budget: int,
              popsize: int, active: bool) -> int | None:  # fmt: skip
    """The same for ``cma`` (imported here: a test extra)."""
    import cma

    x0 = [(low + high) / 2] * d
    options = {"popsize": popsize, "seed": seed, "verbose": -9, "bounds": [low, high], "CMA_active": active}
    es = cma.CMAEvolutionStrategy(x0, sigma0 * (high - low) / 2, options)  # our sigma0 is relative to half-width
    while es.countevals < budget:
        xs = es.ask()
        values = f(np.asarray(xs))
        es.tell(xs, list(values))
        if values.min() < target:
            return es.countevals
    return None


def compare(name: str) -> dict[str, list[int | None]]:
    """Evaluations per seed: ours, cma with ``CMA_active=False`` and cma's default, on problem ``name``."""
    f, d, low, high = PROBLEMS[name]
    out: dict[str, list[int | None]] = {"ours": [], "cma_plain": [], "cma_active": []}
    for seed in SEEDS:
        n, opt = evals_ours(f, d, low, high, SIGMA0, seed, TARGET, BUDGET)
        out["ours"].append(n)
        for key, active in (("cma_plain", False), ("cma_active", True)):
            out[key].append(evals_cma(f, d, low, high, SIGMA0, seed, TARGET, BUDGET, opt.options["population"], active))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="the JSON to write")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    result: dict[str, Any] = {"command": "python benchmarks/cmaes_vs_cma.py " + " ".join(argv or sys.argv[1:]),
                              "target": TARGET, "budget": BUDGET, "sigma0": SIGMA0, "seeds": list(SEEDS)}  # fmt: skip
    for name in PROBLEMS:
        r = compare(name)
        done = all(v is not None for vs in r.values() for v in vs)
        ratios = ({k: sum(r["ours"]) / sum(r[k]) for k in ("cma_plain", "cma_active")} if done else None)  # type: ignore[arg-type]
        result[name] = {**r, "ratio_ours_to": ratios}
        print(name, r, ratios)
    atomic.write_text(args.out, json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
