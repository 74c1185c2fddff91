"""Model-predictive path integral (MPPI) search, in the form TD-MPC2 plans with (elites, a std refit).

Each iteration samples from N(μ, diag σ²), keeps the top ``elites`` and refits μ and σ to them
with weights w ∝ exp((R − max R) / temperature): subtracting the maximum keeps every weight in
[0, 1] however large the returns (no overflow), and a non-finite return (made -inf by the base
class) gets weight exactly 0. ``elites = population`` is classic MPPI over every sample. All state
is the distribution itself (no hidden noise buffers).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import top_finite
from planner.optimizers.cem import DiagonalGaussian


def mppi_weights(returns: Tensor, temperature: float) -> Tensor:
    """Normalized weights ``[N]`` ∝ exp((R − max R)/temperature); -inf returns get 0. Needs one finite return."""
    finite = torch.isfinite(returns)
    if not finite.any():
        raise ValueError("mppi_weights needs at least one finite return")
    top = returns[finite].max()
    w = torch.where(finite, torch.exp((returns - top) / temperature), torch.zeros_like(returns))
    return w / w.sum()


class MPPI(DiagonalGaussian):
    """MPPI over candidates ``[N, *shape]``; executes the mean.

    Defaults: ``population`` 512, ``elites`` 64, ``iterations`` 6 (TD-MPC2's), ``temperature`` λ = 0.5
    (ours, not TD-MPC2's: TD-MPC2 multiplies, exp(0.5 · (R − max R)), which is λ = 2 in the textbook
    form used here; through MuJoCo at a 40-evaluation budget λ = 2 scored lower on four of the six PlaNet
    tasks and on their mean (BENCHMARKS.md), so λ = 0.5 stays; ``--opt temperature=2`` gives TD-MPC2's
    weighting), ``init_std`` 1 (TD-MPC2's max std 2 on [-1, 1] is mostly clipped away), ``min_std``
    0.05 (TD-MPC2's), ``alpha`` 0. The std refit is the weighted std of the elites about the new mean.
    ``shift`` moves the mean along time and, as TD-MPC2 does, restarts the std at ``init_std``.
    """

    name: ClassVar[str] = "mppi"
    defaults: ClassVar[dict[str, Any]] = {
        "population": 512,
        "elites": 64,
        "iterations": 6,
        "temperature": 0.5,
        "init_std": 1.0,
        "min_std": 0.05,
        "alpha": 0.0,
    }
    reset_std_on_shift: ClassVar[bool] = True

    def _check_options(self) -> None:
        super()._check_options()
        t = self.options["temperature"]
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
            raise ValueError(f"{self.name}: temperature must be a finite number > 0, got {t!r}")

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        elites, values = top_finite(candidates, returns, self.options["elites"])
        if not elites.shape[0]:
            return
        w = mppi_weights(values, float(self.options["temperature"]))
        w = w.view(-1, *([1] * len(self.shape)))
        mean = (w * elites).sum(0)
        self.refit_elites(elites, mean, torch.sqrt((w * (elites - mean) ** 2).sum(0)))
