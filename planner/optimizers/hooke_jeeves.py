"""Hooke-Jeeves pattern search, batched: one ask is a whole sweep of 2d coordinate probes.

Each ask returns ``incumbent ± δ_i e_i`` for every coordinate i of the flattened candidate
(``δ_i = step · half_width_i``): 2d points, the ``+`` probes first then the ``-`` probes. ``tell``
moves to the best probe if it beats the incumbent (δ unchanged), else multiplies δ by ``shrink``.
This is the book's variant (Kochenderfer, Wheeler & Wray, ch. 10): a move to the best improving
probe, not a combined or pattern move, which would need one more evaluation per sweep.

``population`` is not an option: a sweep is always 2d points. The incumbent starts at the box's
center with an unknown return, so the first sweep (and the first after a ``shift``) also carries
the incumbent itself in row 0 (2d + 1 points). Probes beyond the box are clipped onto it (and so
may equal the incumbent, which then counts as no improvement). Non-finite returns never move the
incumbent. Solution: the incumbent. ``shift`` for ``(H, A)`` moves the incumbent forward in time
(the new tail at the center), forgets its return and restores the initial step, since δ only ever
shrinks.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer
from planner.optimizers.local import check_positive, update_incumbent


class HookeJeeves(Optimizer):
    """Coordinate pattern search over candidates ``[N, *shape]`` (N = 2d, or 2d + 1 on a fresh start).

    Options:
        iterations: sweeps per ``optimize`` call (default 30).
        step: initial δ relative to the half-width, in (0, 1] (default 0.5).
        shrink: δ factor after a sweep without improvement, in (0, 1) (default 0.5).
        min_step: δ never goes below this (relative; default 1e-7, about float32 resolution).
    """

    name: ClassVar[str] = "hooke-jeeves"
    defaults: ClassVar[dict[str, Any]] = {"iterations": 30, "step": 0.5, "shrink": 0.5, "min_step": 1e-7}

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        check_positive(self.name, "step", o["step"], 1.0)
        check_positive(self.name, "shrink", o["shrink"], 1.0, strict_upper=True)
        check_positive(self.name, "min_step", o["min_step"], o["step"])

    @property
    def sweep_size(self) -> int:
        """Probes per sweep, 2d."""
        return 2 * math.prod(self.shape)

    def _reset(self) -> None:
        self.incumbent = self.center.clone()
        self.incumbent_return: float | None = None
        self.step = float(self.options["step"])

    def _ask(self) -> Tensor:
        d = math.prod(self.shape)
        delta = torch.diag((self.step * self.half_width).reshape(d)).reshape(d, *self.shape)
        probes = torch.cat([self.incumbent + delta, self.incumbent - delta])
        return torch.cat([self.incumbent[None], probes]) if self.incumbent_return is None else probes

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        self.incumbent, self.incumbent_return, moved = update_incumbent(
            self.incumbent, self.incumbent_return, candidates, returns
        )
        if not moved:
            self.step = max(self.step * self.options["shrink"], self.options["min_step"])

    def _solution(self) -> Tensor:
        return self.incumbent

    def _shift(self, steps: int) -> None:
        self.incumbent = self.shift_time(self.incumbent, steps, self.center[-1])
        self.incumbent_return = None
        self.step = float(self.options["step"])

    def _state(self) -> dict[str, Tensor]:
        """``incumbent [*shape]`` and ``step []`` (δ relative to the half-width)."""
        return {"incumbent": self.incumbent, "step": torch.tensor(self.step, dtype=self.low.dtype)}
