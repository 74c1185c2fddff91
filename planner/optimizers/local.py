"""Local search: hill climbing around one incumbent with an adaptive Gaussian step.

Each ask proposes ``population`` perturbations ``θ + σ · half_width · N(0, I)`` of the incumbent θ
(Kochenderfer, Wheeler & Wray, ch. 10). ``tell`` moves the incumbent to the best candidate told if
it beats the incumbent's return, and then grows σ (× ``grow``); otherwise σ shrinks (× ``shrink``).
σ is relative to the box's half-width and stays within ``[min_sigma, max_sigma]``.

The incumbent starts at the box's center with an unknown return, so the first ask (and the first
after a ``shift``) puts the incumbent itself in row 0 and ``population - 1`` perturbations after
it; from then on the incumbent's return is known and every row is a perturbation. Returns are
taken at face value: a lucky noisy evaluation of the incumbent is not re-evaluated.

Non-finite returns are the worst: such a candidate never becomes the incumbent. Solution: the
incumbent. ``shift`` for ``(H, A)`` moves the incumbent forward in time (the new tail at the
center), forgets its return and restores the initial σ.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer


def update_incumbent(
    incumbent: Tensor, incumbent_return: float | None, candidates: Tensor, returns: Tensor
) -> tuple[Tensor, float, bool]:
    """Hill-climbing acceptance shared by local search and Hooke-Jeeves.

    ``incumbent_return`` None means the incumbent has not been evaluated: its return is then read
    from the rows of ``candidates`` equal to it (-inf if none is). The best row replaces the
    incumbent only if strictly better, so a non-finite return never does. Returns the new
    incumbent, its return and whether it moved.
    """
    if incumbent_return is None:
        same = (candidates == incumbent).flatten(1).all(1)
        incumbent_return = float(returns[same].max()) if bool(same.any()) else -math.inf
    best = int(torch.argmax(returns))
    if float(returns[best]) > incumbent_return:
        return candidates[best].clone(), float(returns[best]), True
    return incumbent, incumbent_return, False


def check_positive(name: str, key: str, value: Any, upper: float = math.inf, strict_upper: bool = False) -> None:
    """Refuse an option that is not a finite number in ``(0, upper]`` (``(0, upper)`` if strict)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value < math.inf
    ok = ok and (value < upper if strict_upper else value <= upper)
    if not ok:
        bound = f"< {upper}" if strict_upper else (f"<= {upper}" if upper < math.inf else "finite")
        raise ValueError(f"{name}: {key} must be a number > 0 and {bound}, got {value!r}")


class LocalSearch(Optimizer):
    """Adaptive-step hill climbing over candidates ``[N, *shape]``.

    Options:
        population: perturbations per ask (default 10).
        iterations: asks per ``optimize`` call (default 30).
        sigma: initial step, relative to the half-width (default 0.2).
        shrink: σ factor after a round without improvement, in (0, 1) (default 0.5).
        grow: σ factor after an improving round, >= 1 (default 1.5).
        min_sigma, max_sigma: σ stays within these (defaults 1e-6 and 1.0).
    """

    name: ClassVar[str] = "local"
    defaults: ClassVar[dict[str, Any]] = {
        "population": 10,
        "iterations": 30,
        "sigma": 0.2,
        "shrink": 0.5,
        "grow": 1.5,
        "min_sigma": 1e-6,
        "max_sigma": 1.0,
    }

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        check_positive(self.name, "shrink", o["shrink"], 1.0, strict_upper=True)
        check_positive(self.name, "min_sigma", o["min_sigma"])
        check_positive(self.name, "max_sigma", o["max_sigma"])
        check_positive(self.name, "sigma", o["sigma"])
        if not isinstance(o["grow"], (int, float)) or isinstance(o["grow"], bool) or not 1 <= o["grow"] < math.inf:
            raise ValueError(f"{self.name}: grow must be a finite number >= 1, got {o['grow']!r}")
        if not o["min_sigma"] <= o["sigma"] <= o["max_sigma"]:
            raise ValueError(
                f"{self.name}: need min_sigma <= sigma <= max_sigma, got "
                f"{o['min_sigma']} <= {o['sigma']} <= {o['max_sigma']}"
            )

    def _reset(self) -> None:
        self.incumbent = self.center.clone()
        self.incumbent_return: float | None = None
        self.sigma = float(self.options["sigma"])

    def _ask(self) -> Tensor:
        n = self.options["population"]
        fresh = self.incumbent_return is None
        noise = self.randn(n - 1 if fresh else n)
        proposals = self.incumbent + self.sigma * self.half_width * noise
        return torch.cat([self.incumbent[None], proposals]) if fresh else proposals

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        self.incumbent, self.incumbent_return, moved = update_incumbent(
            self.incumbent, self.incumbent_return, candidates, returns
        )
        o = self.options
        if moved:
            self.sigma = min(self.sigma * o["grow"], o["max_sigma"])
        else:
            self.sigma = max(self.sigma * o["shrink"], o["min_sigma"])

    def _solution(self) -> Tensor:
        return self.incumbent

    def _shift(self, steps: int) -> None:
        self.incumbent = self.shift_time(self.incumbent, steps, self.center[-1])
        self.incumbent_return = None
        self.sigma = float(self.options["sigma"])

    def _state(self) -> dict[str, Tensor]:
        """``incumbent [*shape]`` and ``step []`` (σ relative to the half-width)."""
        return {"incumbent": self.incumbent, "step": torch.tensor(self.sigma, dtype=self.low.dtype)}
