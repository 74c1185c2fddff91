"""The race's 2-D terrains: evaluators of points ``[N, 2] -> [N]`` (or ``[E, N, 2] -> [E, N]``), maximized.

Each has a known global optimum, a success ``radius`` around it and square bounds:

* ``bowl`` — one smooth optimum; success means precision (within 0.1 of the optimum).
* ``traps`` — a bowl around the optimum plus four local peaks (the upper envelope of concave
  quadratics): a broad one over the box's center, where single-point methods start, and a decoy
  beside the optimum.
* ``rugged`` — a shifted Rastrigin function: a local optimum near every integer offset from the
  global one.

Within ``radius`` of the optimum the value falls strictly with the distance from it (the disk lies
inside the optimum's basin of attraction), which ``tests/test_toy.py`` checks on a grid.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from planner.protocols import batch_dims


@dataclass(frozen=True)
class Terrain:
    """A 2-D maximization problem with a known answer."""

    name: str
    """Registry name."""
    function: Callable[[Tensor], Tensor]
    """Points ``[..., 2]`` (float64) -> values ``[...]``."""
    low: float
    """Lower bound of both coordinates."""
    high: float
    """Upper bound of both coordinates."""
    optimum: tuple[float, float]
    """Where the global maximum is."""
    radius: float
    """A solution within this distance of ``optimum`` counts as a success."""

    shape: tuple[int, ...] = (2,)
    """Trailing shape of one candidate (the Evaluator protocol's ``shape``)."""

    def evaluate(self, candidates: Tensor) -> Tensor:
        """Values of ``[N, 2]`` (or ``[E, N, 2]``) points, float32 ``[N]`` (``[E, N]``); higher is better."""
        batch_dims(candidates, self.shape, f"terrain {self.name}")
        return self.function(candidates.to(torch.float64)).to(torch.float32)

    @property
    def optimum_value(self) -> float:
        return float(self.function(torch.tensor(self.optimum, dtype=torch.float64)))

    def distance(self, points: Tensor) -> Tensor:
        """Distance ``[...]`` of points ``[..., 2]`` from the optimum."""
        return torch.linalg.vector_norm(points.to(torch.float64) - torch.tensor(self.optimum, dtype=torch.float64),
                                        dim=-1)

    def success(self, points: Tensor) -> Tensor:
        """Whether points ``[..., 2]`` lie within ``radius`` of the optimum, ``[...]`` bool."""
        return self.distance(points) <= self.radius

    def axis(self, resolution: int) -> np.ndarray:
        """The ``resolution`` coordinates from ``low`` to ``high`` that ``image`` samples along each axis."""
        return np.linspace(self.low, self.high, int(resolution))

    def image(self, resolution: int = 128) -> np.ndarray:
        """Values on a grid, float32 ``[resolution, resolution]``: ``image[i, j] = f(x=axis[j], y=axis[i])``.

        Row 0 is ``y = low``; flip vertically (``origin="lower"`` in matplotlib) to show y upward.
        """
        if resolution < 2:
            raise ValueError(f"resolution must be >= 2, got {resolution}")
        a = torch.from_numpy(self.axis(resolution))
        y, x = torch.meshgrid(a, a, indexing="ij")
        return self.function(torch.stack([x, y], -1)).to(torch.float32).numpy()


def _bowl(points: Tensor) -> Tensor:
    return -((points - points.new_tensor(BOWL_OPTIMUM)) ** 2).sum(-1)


BOWL_OPTIMUM = (1.5, -2.0)

# traps: max over concave quadratics h − ‖x − m‖²/w²; the first holds the global optimum. The broad
# second one covers the box's center, where the single-point methods start: their first steps
# (a quarter of the box) still land inside it, so they climb to its peak. Every trap's peak lies above
# the other pieces where it stands (so it is a local maximum) and below the optimum's piece at the
# success radius (−0.11), so a best-so-far inside the success disk is never displaced by a trap.
TRAPS_OPTIMUM = (3.5, 3.5)
TRAPS_PIECES = (
    # (m_x, m_y, h, w)
    (*TRAPS_OPTIMUM, 0.0, 1.5),
    (-0.5, -0.5, -1.0, 4.0),
    (-3.5, 3.0, -0.8, 1.0),
    (3.0, -3.5, -0.6, 1.0),
    (1.0, 4.0, -0.5, 0.8),  # a decoy 2.5 from the optimum
)


def _traps(points: Tensor) -> Tensor:
    p = points.new_tensor(TRAPS_PIECES)  # [K, 4]
    d2 = ((points.unsqueeze(-2) - p[:, :2]) ** 2).sum(-1)  # [..., K]
    return (p[:, 2] - d2 / p[:, 3] ** 2).amax(-1)


RUGGED_OPTIMUM = (1.3, -0.7)


def _rugged(points: Tensor) -> Tensor:
    z = points - points.new_tensor(RUGGED_OPTIMUM)
    return -(10.0 * 2 + (z**2 - 10.0 * torch.cos(2 * math.pi * z)).sum(-1))


TERRAINS: dict[str, Terrain] = {
    t.name: t
    for t in (
        Terrain("bowl", _bowl, -5.0, 5.0, BOWL_OPTIMUM, radius=0.1),
        Terrain("traps", _traps, -5.0, 5.0, TRAPS_OPTIMUM, radius=0.5),
        # Rastrigin's basin around the optimum reaches 0.5 along each axis; 0.4 stays inside it.
        Terrain("rugged", _rugged, -5.12, 5.12, RUGGED_OPTIMUM, radius=0.4),
    )
}


def make_terrain(name: str) -> Terrain:
    """The terrain registered as ``name``; unknown names are refused with the accepted ones."""
    if name not in TERRAINS:
        raise ValueError(f"unknown terrain {name!r}; choose from: {', '.join(TERRAINS)}")
    return TERRAINS[name]
