"""Genetic algorithm (Kochenderfer, Wheeler & Wray, ch. 10): truncation selection, uniform crossover,
Gaussian mutation, elitism.

Each generation the top ``elites`` of the evaluated population are the parents; every child takes
each component from one of two random parents (probability ½ each) and adds N(0, (mutation ·
half width)²). The best candidate told so far joins the next population unchanged, so the best
return of a generation never falls below the best before it (with a deterministic objective).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer, top_finite


class GeneticAlgorithm(Optimizer):
    """GA over candidates ``[N, *shape]``; the solution is the best candidate ever told.

    Defaults: ``population`` 100, ``elites`` 20 (truncation to the top 20%, the book's ρ ≈ 0.2),
    ``iterations`` 20 (2000 evaluations, about one PlaNet iteration pair), ``mutation`` 0.1 (std
    as a fraction of the half width). The first population is uniform in the bounds.
    ``ask`` gives the pending population until ``tell`` breeds the next one. Parents are the top
    ``elites`` with finite returns (fewer when fewer are finite; any when none is).
    """

    name: ClassVar[str] = "ga"
    defaults: ClassVar[dict[str, Any]] = {"population": 100, "elites": 20, "iterations": 20, "mutation": 0.1}

    def _check_options(self) -> None:
        super()._check_options()
        m = self.options["mutation"]
        if not (isinstance(m, (int, float)) and math.isfinite(m) and m >= 0):
            raise ValueError(f"{self.name}: mutation must be a finite number >= 0, got {m!r}")

    def _reset(self) -> None:
        n = self.options["population"]
        self.pending = self.uniform(n)  # [P, *shape] what ask() gives next
        self.population = self.pending.clone()  # [P, *shape] the last population told
        self.returns = torch.full((n,), -math.inf, device=self.device)  # [P] its returns

    def _ask(self) -> Tensor:
        return self.pending

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        self.population, self.returns = candidates.clone(), returns.clone()
        n, k = self.options["population"], self.options["elites"]
        parents, _ = top_finite(candidates, returns, k)  # [≤K, *shape]: only finite ones while any exist
        if not parents.shape[0]:
            parents = candidates[torch.topk(returns, min(k, returns.shape[0])).indices]
        carry = self.best_candidate is not None
        m = n - int(carry)
        pick = torch.randint(parents.shape[0], (2, m), generator=self.generator, device=self.device)
        mask = self.rand(m) < 0.5
        children = torch.where(mask, parents[pick[0]], parents[pick[1]])
        children = children + float(self.options["mutation"]) * self.half_width * self.randn(m)
        if carry:
            children = torch.cat([self.best_candidate.unsqueeze(0), children], 0)
        self.pending = self.clip(children)

    def _solution(self) -> Tensor:
        return self.center if self.best_candidate is None else self.best_candidate

    def _shift(self, steps: int) -> None:
        h = self.shape[0]
        fresh = self.uniform(self.pending.shape[0])[:, h - steps :]  # [P, steps, ...] new last steps
        self.pending = self.shift_time(self.pending, steps, fresh.transpose(0, 1), axis=1)

    def _state(self) -> dict[str, Tensor]:
        return {"population": self.population, "returns": self.returns}
