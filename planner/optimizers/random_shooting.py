"""Random shooting: candidates uniform within the bounds, execute the best one seen.

The baseline every other optimizer must beat at an equal evaluation budget. It keeps no
distribution: its whole state is the best candidate the base class remembers.
"""

from __future__ import annotations

from typing import Any, ClassVar

from torch import Tensor

from planner.optimizers.base import Optimizer


class RandomShooting(Optimizer):
    """Uniform candidates in ``[low, high]``; the solution is the best candidate told (the center if none).

    Defaults: ``population`` 1000 and ``iterations`` 1, one PlaNet-sized batch per decision.
    """

    name: ClassVar[str] = "random"
    defaults: ClassVar[dict[str, Any]] = {"population": 1000, "iterations": 1}

    def _reset(self) -> None:
        pass  # nothing beyond the best-so-far the base class keeps

    def _ask(self) -> Tensor:
        return self.uniform(self.options["population"])

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        pass  # the base class already keeps the best candidate

    def _solution(self) -> Tensor:
        return self.center if self.best_candidate is None else self.best_candidate

    def _shift(self, steps: int) -> None:
        pass  # nothing to carry: shift() already forgot the best of the old problem

    def _state(self) -> dict[str, Tensor]:
        return {"solution": self._solution()}
