"""Isotropic evolution strategy of Salimans et al. 2017 ("OpenAI ES") with mirrored pairs.

The search runs in coordinates scaled by the half width of the bounds, z = (x − center)/half width,
so one σ and one learning rate fit any box. Candidates are M mirrored pairs, x = μ ± σε (first the
M "+" candidates, then their M mirrors in the same order), and

    μ ← μ + lr/(N σ) · Σ_pairs (R⁺ᵢ − R⁻ᵢ) εᵢ,   N = population = 2M,

which is Salimans' θ ← θ + α/(nσ) Σ_j F_j ε_j over all n samples with ε_{−} = −ε_{+}. εᵢ is
recovered from the told pair as (x⁺ᵢ − x⁻ᵢ)/(2σ), which clipping at the bounds keeps
antisymmetric: a pair with equal returns contributes nothing, exactly. Returns are first mapped
elementwise by ``normalize`` ("rank": centered ranks in [−½, ½] with ties sharing a rank, as
Salimans did; "none": raw returns with -inf replaced by the worst finite one), and both maps send
equal returns to equal values, so they keep that property.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer


def centered_ranks(returns: Tensor) -> Tensor:
    """Ranks of ``returns [N]`` scaled to [−½, ½] (worst −½, best ½); equal returns share their mean rank."""
    n = returns.shape[0]
    if n == 1:
        return torch.zeros_like(returns)
    ordered = torch.sort(returns).values
    below = torch.searchsorted(ordered, returns, right=False)  # how many are smaller
    upto = torch.searchsorted(ordered, returns, right=True)  # how many are smaller or equal
    rank = (below + upto - 1).to(returns.dtype) / 2  # 0-based, ties averaged
    return rank / (n - 1) - 0.5


class OpenAIES(Optimizer):
    """Isotropic mirrored ES over candidates ``[N, *shape]``; executes the mean μ.

    Defaults: ``population`` 100 (even: 50 pairs), ``iterations`` 20, ``sigma`` 0.1 (in half
    widths), ``lr`` 0.1 (α, plain gradient ascent; with rank-normalized returns a step is about
    lr·(Σ|ΔR|)/(Nσ) ≈ lr half widths, a sensible pace for 20 iterations), ``normalize`` "rank",
    ``execute`` "mean" ("best": the best candidate told since the last reset/shift).
    """

    name: ClassVar[str] = "openai-es"
    defaults: ClassVar[dict[str, Any]] = {
        "population": 100,
        "iterations": 20,
        "sigma": 0.1,
        "lr": 0.1,
        "normalize": "rank",
        "execute": "mean",
    }

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        if o["population"] % 2:
            raise ValueError(f"{self.name}: population must be even for mirrored pairs, got {o['population']}")
        for key in ("sigma", "lr"):
            if not float(o[key]) > 0:
                raise ValueError(f"{self.name}: {key} must be > 0, got {o[key]!r}")
        if o["normalize"] not in ("rank", "none"):
            raise ValueError(f"{self.name}: normalize must be 'rank' or 'none', got {o['normalize']!r}")
        if o["execute"] not in ("mean", "best"):
            raise ValueError(f"{self.name}: execute must be 'mean' or 'best', got {o['execute']!r}")

    def _reset(self) -> None:
        self.z = torch.zeros(self.shape, device=self.device)  # μ in half-width coordinates

    @property
    def mean(self) -> Tensor:
        """μ ``[*shape]`` in the candidates' units."""
        return self.center + self.half_width * self.z

    def _ask(self) -> Tensor:
        eps = self.randn(self.options["population"] // 2)
        z = self.z + float(self.options["sigma"]) * torch.cat([eps, -eps], 0)
        return self.center + self.half_width * z

    def normalized(self, returns: Tensor) -> Tensor:
        """``returns [N]`` mapped elementwise (equal in, equal out) as ``normalize`` says."""
        if self.options["normalize"] == "rank":
            return centered_ranks(returns)
        finite = torch.isfinite(returns)
        return torch.where(finite, returns, returns[finite].min())

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        n = candidates.shape[0]
        if n % 2:
            raise ValueError(f"{self.name}.tell(): candidates must be mirrored pairs [2M, *shape], got {n}")
        if not torch.isfinite(returns).any():
            return
        sigma, m = float(self.options["sigma"]), n // 2
        z = (candidates - self.center) / self.half_width
        eps = (z[:m] - z[m:]) / (2 * sigma)  # [M, *shape]
        r = self.normalized(returns)
        diff = (r[:m] - r[m:]).view(-1, *([1] * len(self.shape)))
        step = float(self.options["lr"]) / (n * sigma) * (diff * eps).sum(0)
        self.z = torch.clamp(self.z + step, -1.0, 1.0)  # μ stays in the box, where pairs can still differ

    def _solution(self) -> Tensor:
        if self.options["execute"] == "best" and self.best_candidate is not None:
            return self.best_candidate
        return self.mean

    def _shift(self, steps: int) -> None:
        mean = self.shift_time(self.mean, steps, self.center[self.shape[0] - steps :])  # in the candidates' units
        self.z = torch.clamp((mean - self.center) / self.half_width, -1.0, 1.0)

    def _state(self) -> dict[str, Tensor]:
        sigma = float(self.options["sigma"]) * self.half_width
        return {"mean": self.mean, "std": sigma.expand(self.shape)}
