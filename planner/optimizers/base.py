"""The ask/tell template every optimizer follows.

Candidates are batch first: ``ask()`` gives ``[N, *shape]``, ``tell`` takes those candidates and
their returns ``[N]`` (higher is better). The base class owns what every optimizer must do the
same way: option checking against one vocabulary, bounds, seeding, treating non-finite returns as
the worst possible, remembering the best candidate ever told, and the warm-start ``shift`` along
the time axis (axis 0 of ``shape`` when ``shape`` has two or more axes, as ``(H, A)`` does).

A subclass sets ``name`` and ``defaults`` (every option it accepts, with its default value) and
implements ``_reset``, ``_ask``, ``_tell``, ``_solution``, ``_shift`` and ``_state``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

#: The smallest step size, in units of the box's half width, that CMA-ES and rank-ES keep: a search
#: that converges for thousands of iterations stays finite (no 0 · inf, no division by zero).
SIGMA_MIN = 1e-20

#: Options shared by many optimizers, with the meaning each has everywhere.
VOCABULARY = {
    "population": "candidates evaluated per iteration (N)",
    "elites": "candidates kept or refit to per iteration (K)",
    "iterations": "iterations one call of optimize() runs by default (I)",
}


class Optimizer:
    """Batched ask/tell search over candidates of shape ``shape`` within ``[low, high]``.

    Args:
        shape: trailing shape of one candidate, e.g. ``(H, A)`` or ``(dim θ,)``.
        low, high: bounds, scalars or tensors broadcastable to ``shape``; every candidate asked and
            every solution lies within them.
        seed: seeds the optimizer's own generator; the same seed gives the same search.
        device: where candidates are made.
        **options: this optimizer's options (see ``defaults``); an option it does not use is refused.
    """

    name: ClassVar[str] = ""
    defaults: ClassVar[dict[str, Any]] = {}

    def __init__(
        self,
        shape: tuple[int, ...] | list[int],
        low: float | Tensor = -1.0,
        high: float | Tensor = 1.0,
        seed: int = 0,
        device: str | torch.device = "cpu",
        **options: Any,
    ) -> None:
        unknown = sorted(set(options) - set(self.defaults))
        if unknown:
            raise ValueError(
                f"optimizer {self.name!r} does not use option(s) {', '.join(unknown)}; "
                f"it accepts: {', '.join(sorted(self.defaults)) or 'none'}"
            )
        self.options: dict[str, Any] = {**self.defaults, **options}
        self.shape = tuple(int(s) for s in shape)
        if not self.shape or any(s < 1 for s in self.shape):
            raise ValueError(f"shape must be a non-empty tuple of positive sizes, got {list(self.shape)}")
        self.device = torch.device(device)
        self.low = torch.broadcast_to(torch.as_tensor(low, dtype=torch.float32, device=self.device), self.shape)
        self.high = torch.broadcast_to(torch.as_tensor(high, dtype=torch.float32, device=self.device), self.shape)
        if not (torch.isfinite(self.low).all() and torch.isfinite(self.high).all() and (self.low < self.high).all()):
            raise ValueError("bounds must be finite with low < high everywhere")
        # computed once: the bounds never change, and tell/ask read these every iteration
        self._center = (self.low + self.high) / 2
        self._half_width = (self.high - self.low) / 2
        self.seed = int(seed)
        self._check_options()
        self.generator = torch.Generator(device=self.device)
        self.reset()

    # ----------------------------------------------------------------- public API
    @property
    def iterations(self) -> int:
        """Iterations one call of ``optimize`` runs when not told otherwise."""
        return int(self.options.get("iterations", 1))

    def reset(self) -> None:
        """Forget everything: back to the initial distribution or population and the seed's stream."""
        self.generator.manual_seed(self.seed)
        self.reinitialize()

    def reinitialize(self) -> None:
        """A new search from the running random stream: the initial distribution, or an initial
        population drawn afresh. What a controller does between decisions without warm start, so
        that successive decisions never replay one set of samples (``reset`` rewinds the stream)."""
        self.best_candidate: Tensor | None = None
        self.best_return = -math.inf
        self.evaluations = 0
        self._reset()

    def ask(self) -> Tensor:
        """Candidates to evaluate next, ``[N, *shape]``, within the bounds."""
        candidates = self.clip(self._ask())
        self._check_candidates(candidates, "ask()")
        return candidates

    def tell(self, candidates: Tensor, returns: Tensor) -> None:
        """Update from ``candidates [N, *shape]`` and their ``returns [N]``; neither is modified."""
        self._check_candidates(candidates, "tell()")
        returns = torch.as_tensor(returns, device=self.device)
        if returns.shape != candidates.shape[:1]:
            raise ValueError(
                f"{self.name}: returns must be [N]={list(candidates.shape[:1])}, got {list(returns.shape)}"
            )
        returns = self.sanitize(returns)
        self.evaluations += int(candidates.shape[0])
        top = float(returns.max())
        if top > self.best_return:
            self.best_return = top
            self.best_candidate = candidates[int(torch.argmax(returns))].detach().clone()
        self._tell(candidates.detach(), returns)

    def solution(self) -> Tensor:
        """The plan to execute, ``[*shape]``, within the bounds."""
        return self.clip(self._solution()).clone()

    def shift(self, steps: int = 1) -> None:
        """Warm start for the next decision: drop the first ``steps`` time steps and pad the end.

        Only shapes with a time axis (two or more axes, e.g. ``(H, A)``) are shifted; for flat
        shapes (policy parameters, points) this only forgets the best-so-far, since the problem
        changed.
        """
        if steps < 0:
            raise ValueError(f"shift steps must be >= 0, got {steps}")
        self.best_candidate = None
        self.best_return = -math.inf
        if steps and len(self.shape) >= 2:
            self._shift(min(int(steps), self.shape[0]))

    def start_at(self, x: Tensor) -> None:
        """Centre the next candidates on ``x [*shape]`` (a prior's plan), where the family has a data-space
        mean to move; the others (population, simplex and pattern methods, CMA-ES's normalized space,
        OpenAI ES) ignore it and see the prior only as a candidate."""

    @property
    def state(self) -> dict[str, Tensor]:
        """A snapshot (copies) of the distribution or population, for logging."""
        return {k: v.detach().clone() for k, v in self._state().items()}

    # ----------------------------------------------------------------- helpers for subclasses
    def clip(self, x: Tensor) -> Tensor:
        """Clamp ``[..., *shape]`` into the bounds."""
        return torch.maximum(torch.minimum(x, self.high), self.low)

    @staticmethod
    def sanitize(returns: Tensor) -> Tensor:
        """Returns as float32 with NaN and ±inf made the worst possible (-inf); a copy."""
        return torch.nan_to_num(returns.detach().to(torch.float32), nan=-math.inf, posinf=-math.inf, neginf=-math.inf)

    def randn(self, *lead: int) -> Tensor:
        """Standard normal noise ``[*lead, *shape]`` from the optimizer's generator."""
        return torch.randn(*lead, *self.shape, generator=self.generator, device=self.device)

    def rand(self, *lead: int) -> Tensor:
        """Uniform [0, 1) noise ``[*lead, *shape]`` from the optimizer's generator."""
        return torch.rand(*lead, *self.shape, generator=self.generator, device=self.device)

    def uniform(self, n: int) -> Tensor:
        """``n`` candidates uniform within the bounds, ``[n, *shape]``."""
        return self.low + (self.high - self.low) * self.rand(n)

    @property
    def center(self) -> Tensor:
        """The middle of the box, ``[*shape]`` (read-only: shared by every caller)."""
        return self._center

    @property
    def half_width(self) -> Tensor:
        """Half the box's width, ``[*shape]`` (read-only: shared by every caller)."""
        return self._half_width

    def shift_time(self, x: Tensor, steps: int, fill: Tensor | float, axis: int = 0) -> Tensor:
        """``x`` with its time axis ``axis`` moved forward by ``steps``; the end padded with ``fill``.

        ``fill`` broadcasts to one time slice (e.g. the initial mean's last row).
        """
        x = torch.movedim(x, axis, 0)
        out = torch.empty_like(x)
        out[:-steps or None] = x[steps:]
        out[x.shape[0] - steps :] = torch.as_tensor(fill, dtype=x.dtype, device=x.device)
        return torch.movedim(out, 0, axis)

    def _check_candidates(self, candidates: Tensor, where: str) -> None:
        if candidates.ndim != len(self.shape) + 1 or tuple(candidates.shape[1:]) != self.shape:
            raise ValueError(
                f"{self.name}.{where}: candidates must be [N, *{list(self.shape)}], got {list(candidates.shape)}"
            )

    def _check_options(self) -> None:
        """Validate the option values; subclasses may extend (call super)."""
        o = self.options
        for key in ("population", "elites", "iterations"):
            if key in o and (not isinstance(o[key], int) or isinstance(o[key], bool) or o[key] < 1):
                raise ValueError(f"{self.name}: {key} must be a positive integer, got {o[key]!r}")
        if "elites" in o and "population" in o and o["elites"] > o["population"]:
            raise ValueError(
                f"{self.name}: elites ({o['elites']}) must not exceed population ({o['population']})"
            )

    # ----------------------------------------------------------------- to implement
    def _reset(self) -> None:
        raise NotImplementedError

    def _ask(self) -> Tensor:
        raise NotImplementedError

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        raise NotImplementedError

    def _solution(self) -> Tensor:
        raise NotImplementedError

    def _shift(self, steps: int) -> None:
        raise NotImplementedError

    def _state(self) -> dict[str, Tensor]:
        raise NotImplementedError


def top_finite(candidates: Tensor, returns: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The best ``k`` candidates ``[≤k, *shape]`` and returns, best first, leaving out non-finite returns."""
    values, index = torch.topk(returns, min(k, returns.shape[0]))
    # sorted, NaN counting as the largest: when both ends are finite, all are (the common case, no mask)
    if values.numel() and math.isfinite(values[0]) and math.isfinite(values[-1]):
        return candidates[index], values
    keep = torch.isfinite(values)
    return candidates[index[keep]], values[keep]
