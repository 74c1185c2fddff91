"""Nelder-Mead simplex search as a batched ask/tell state machine.

The simplex has d + 1 vertices; ``tell`` keeps them sorted best first (higher return is better).
Phases:

- ``init``: ask returns the d + 1 initial vertices: the box's center and ``center + size ·
  half_width_i · e_i`` for each coordinate i.
- ``step``: with centroid c of the d best vertices and worst vertex w, ask returns four points
  at once: reflection ``r = c + α (c − w)``, expansion ``e = c + γ (r − c)``, outside contraction
  ``c + ρ (r − c)`` and inside contraction ``c − ρ (c − w)``. ``tell`` then decides exactly as
  sequential Nelder-Mead (Lagarias et al. 1998, turned to maximization) would from the same
  values: r better than the best → the better of e and r; r better than the second worst → r;
  r better than the worst → the outside contraction if not worse than r, else shrink; otherwise
  the inside contraction if better than w, else shrink. The unused points are the price of one
  round per iteration instead of up to three, so the iterates are those of sequential
  Nelder-Mead with up to 3 extra evaluations per iteration.
- ``shrink``: ask returns the d vertices moved toward the best, ``b + σ_s (v − b)``.

``tell`` must get the batch the current phase asked for (d + 1, 4 or d rows); the candidates told
(clipped into the box by ``ask``) become the vertices. Clipping can flatten the simplex against a
face, a known weakness of simplex methods under bounds. Non-finite returns rank worst, so such a
point is accepted only where any finite one would be and is never the best vertex unless every
vertex is non-finite. Solution: the best vertex (the center before the first tell).

Nelder-Mead degrades past about 10–15 dimensions; larger problems get a warning, not a refusal.
``population`` is not an option (the phase fixes the batch). ``shift`` for ``(H, A)`` rebuilds the
initial simplex around the best vertex moved forward in time (the new tail at the center), since
a shifted simplex would be flat along the new tail; it is then re-evaluated.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer
from planner.optimizers.local import check_positive

#: Above this many dimensions Nelder-Mead is known to stall; warn.
MAX_RECOMMENDED_DIM = 15


class NelderMead(Optimizer):
    """Nelder-Mead over candidates ``[N, *shape]`` (N = d + 1, 4 or d depending on the phase).

    Options:
        iterations: ask/tell rounds per ``optimize`` call (default 50).
        size: initial simplex edge relative to the half-width, in (0, 1] (default 0.5).
        reflection: α > 0 (default 1). expansion: γ > max(1, α) (default 2).
        contraction: ρ in (0, 1) (default 0.5). shrink: σ_s in (0, 1) (default 0.5).
    """

    name: ClassVar[str] = "nelder-mead"
    defaults: ClassVar[dict[str, Any]] = {
        "iterations": 50,
        "size": 0.5,
        "reflection": 1.0,
        "expansion": 2.0,
        "contraction": 0.5,
        "shrink": 0.5,
    }

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        check_positive(self.name, "size", o["size"], 1.0)
        check_positive(self.name, "reflection", o["reflection"])
        check_positive(self.name, "expansion", o["expansion"])
        if not o["expansion"] > max(1.0, o["reflection"]):
            raise ValueError(f"{self.name}: expansion must exceed max(1, reflection), got {o['expansion']!r}")
        check_positive(self.name, "contraction", o["contraction"], 1.0, strict_upper=True)
        check_positive(self.name, "shrink", o["shrink"], 1.0, strict_upper=True)
        d = math.prod(self.shape)
        if d > MAX_RECOMMENDED_DIM:
            warnings.warn(
                f"nelder-mead on {d} dimensions: it tends to stall above {MAX_RECOMMENDED_DIM}; consider cmaes or cem",
                stacklevel=3,
            )

    # ----------------------------------------------------------------- helpers
    def _flat(self, x: Tensor) -> Tensor:
        return x.reshape(*x.shape[: x.ndim - len(self.shape)], -1).double()

    def _unflat(self, x: Tensor) -> Tensor:
        return x.reshape(*x.shape[:-1], *self.shape).to(self.low.dtype)

    def _initial_simplex(self, base: Tensor) -> None:
        """Vertices ``base`` and ``base + size · half_width_i · e_i`` (flat, float64), unevaluated."""
        edge = self.options["size"] * self._flat(self.half_width)
        self.vertices = torch.cat([base[None], base + torch.diag(edge)])
        self.values = torch.full((self.vertices.shape[0],), math.nan, dtype=torch.float64, device=self.device)
        self.phase = "init"

    def _sort(self) -> None:
        order = torch.sort(self.values, descending=True, stable=True).indices
        self.vertices, self.values = self.vertices[order], self.values[order]

    def _step_points(self) -> Tensor:
        """Reflection, expansion, outside and inside contraction, ``[4, d]``."""
        o = self.options
        centroid = self.vertices[:-1].mean(0)
        worst = self.vertices[-1]
        reflected = centroid + o["reflection"] * (centroid - worst)
        return torch.stack(
            [
                reflected,
                centroid + o["expansion"] * (reflected - centroid),
                centroid + o["contraction"] * (reflected - centroid),
                centroid - o["contraction"] * (centroid - worst),
            ]
        )

    # ----------------------------------------------------------------- template
    def _reset(self) -> None:
        self._initial_simplex(self._flat(self.center))

    def _ask(self) -> Tensor:
        if self.phase == "init":
            points = self.vertices
        elif self.phase == "step":
            points = self._step_points()
        else:
            best = self.vertices[0]
            points = best + self.options["shrink"] * (self.vertices[1:] - best)
        return self._unflat(points)

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        d = self.vertices.shape[1]
        expected = {"init": d + 1, "step": 4, "shrink": d}[self.phase]
        if candidates.shape[0] != expected:
            raise ValueError(
                f"{self.name}: in phase {self.phase!r} tell() takes the {expected} points ask() gave, "
                f"got {candidates.shape[0]}"
            )
        points, values = self._flat(candidates).clone(), returns.double().clone()  # never alias the caller's
        if self.phase == "init":
            self.vertices, self.values = points, values
        elif self.phase == "shrink":
            self.vertices = torch.cat([self.vertices[:1], points])
            self.values = torch.cat([self.values[:1], values])
        else:
            accepted = self._decide(values)
            if accepted is None:
                self.phase = "shrink"
                return
            self.vertices[-1], self.values[-1] = points[accepted], values[accepted]
        self._sort()
        self.phase = "step"

    def _decide(self, values: Tensor) -> int | None:
        """Which of (reflection, expansion, outside, inside) replaces the worst vertex; None: shrink."""
        fr, fe, foc, fic = (float(v) for v in values)
        best, second_worst, worst = float(self.values[0]), float(self.values[-2]), float(self.values[-1])
        if fr > best:
            return 1 if fe > fr else 0
        if fr > second_worst:
            return 0
        if fr > worst:
            return 2 if foc >= fr else None
        return 3 if fic > worst else None

    def _solution(self) -> Tensor:
        return self._unflat(self.vertices[0])

    def _shift(self, steps: int) -> None:
        best = self._unflat(self.vertices[0])
        self._initial_simplex(self._flat(self.shift_time(best, steps, self.center[-1])))

    def _state(self) -> dict[str, Tensor]:
        """``simplex [d + 1, *shape]`` (best first once evaluated) and ``returns [d + 1]`` (NaN: not
        evaluated yet)."""
        return {"simplex": self._unflat(self.vertices), "returns": self.values.to(self.low.dtype)}
