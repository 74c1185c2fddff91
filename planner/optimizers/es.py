"""Evolution strategy with rank weights and mirrored sampling (Kochenderfer, Wheeler & Wray, ch. 10).

Candidates are μ ± σ·ε (the first half μ + σε, the second half its mirror μ − σε). Ranked by
return (rank 1 = best), candidate i gets weight w_i ∝ max(0, log(N/2 + 1) − log(rank_i)),
normalized to sum 1: only the better half counts, the best most. Then, with ε_i recovered from
the told candidates as (x_i − μ)/σ (so clipping at the bounds is accounted for):

    μ ← μ + lr · σ · Σ w_i ε_i                 (lr = 1: the weighted mean of the candidates)
    σ ← σ · sqrt((1 − c) + c · Σ w_i ε_i²)     (c = sigma_lr, per coordinate)

The σ rule is the separable rank-μ update: Σ w ε² is the weighted second moment of the selected
noise, 1 in expectation when ranks carry no information, so σ drifts only where selection
prefers small (near an optimum) or large steps.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import SIGMA_MIN, Optimizer


def rank_weights(n: int) -> Tensor:
    """Weights ``[n]`` for ranks 1..n (1 = best): ∝ max(0, log(n/2 + 1) − log(rank)), summing to 1."""
    if n < 1:
        raise ValueError(f"rank_weights needs n >= 1, got {n}")
    ranks = torch.arange(1, n + 1, dtype=torch.float64)
    w = torch.clamp(math.log(n / 2 + 1) - torch.log(ranks), min=0)
    return (w / w.sum()).to(torch.float32)


class RankES(Optimizer):
    """Rank-weighted ES over candidates ``[N, *shape]`` with a diagonal σ; executes the mean.

    Defaults: ``population`` 100 (even, for mirrored pairs), ``iterations`` 20, ``sigma`` 0.3
    (initial σ as a fraction of the half width), ``sigma_lr`` 0.2 (c above), ``lr`` 1.0,
    ``execute`` "mean" ("best": the best candidate told since the last reset/shift).
    Candidates with non-finite returns get weight 0; with none finite nothing moves. σ never falls
    below ``SIGMA_MIN`` half widths.
    """

    name: ClassVar[str] = "es"
    defaults: ClassVar[dict[str, Any]] = {
        "population": 100,
        "iterations": 20,
        "sigma": 0.3,
        "sigma_lr": 0.2,
        "lr": 1.0,
        "execute": "mean",
    }

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        if o["population"] % 2:
            raise ValueError(f"{self.name}: population must be even for mirrored sampling, got {o['population']}")
        if not float(o["sigma"]) > 0:
            raise ValueError(f"{self.name}: sigma must be > 0, got {o['sigma']!r}")
        if not 0 <= float(o["sigma_lr"]) <= 1:
            raise ValueError(f"{self.name}: sigma_lr must be in [0, 1], got {o['sigma_lr']!r}")
        if not float(o["lr"]) > 0:
            raise ValueError(f"{self.name}: lr must be > 0, got {o['lr']!r}")
        if o["execute"] not in ("mean", "best"):
            raise ValueError(f"{self.name}: execute must be 'mean' or 'best', got {o['execute']!r}")

    @property
    def init_sigma(self) -> Tensor:
        """Initial σ ``[*shape]`` in the candidates' units."""
        return float(self.options["sigma"]) * self.half_width

    def _reset(self) -> None:
        self.mean = self.center.clone()
        self.sigma = self.init_sigma.clone()

    def start_at(self, x: Tensor) -> None:
        self.mean = x.to(self.mean.dtype).clone()

    def _ask(self) -> Tensor:
        eps = self.randn(self.options["population"] // 2)
        return self.mean + self.sigma * torch.cat([eps, -eps], 0)

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        finite = torch.isfinite(returns)
        if not finite.any():
            return
        order = torch.argsort(returns, descending=True, stable=True)
        w = torch.zeros_like(returns)
        w[order] = rank_weights(returns.shape[0]).to(returns.device)
        w = torch.where(finite, w, torch.zeros_like(w))
        w = w / w.sum()
        w = w.view(-1, *([1] * len(self.shape)))
        eps = (candidates - self.mean) / self.sigma
        c = float(self.options["sigma_lr"])
        self.mean = self.clip(self.mean + float(self.options["lr"]) * self.sigma * (w * eps).sum(0))
        sigma = self.sigma * torch.sqrt((1 - c) + c * (w * eps**2).sum(0))
        self.sigma = torch.maximum(sigma, SIGMA_MIN * self.half_width)

    def _solution(self) -> Tensor:
        if self.options["execute"] == "best" and self.best_candidate is not None:
            return self.best_candidate
        return self.mean

    def _shift(self, steps: int) -> None:
        h = self.shape[0]
        self.mean = self.shift_time(self.mean, steps, self.center[h - steps :])
        self.sigma = self.shift_time(self.sigma, steps, self.init_sigma[h - steps :])

    def _state(self) -> dict[str, Tensor]:
        return {"mean": self.mean, "std": self.sigma}
