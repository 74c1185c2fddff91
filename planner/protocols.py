"""The one protocol through which the planner sees any model.

An evaluator scores a batch of candidates by (Monte Carlo) rollouts in some model and returns the
predicted return of each, higher is better. Candidates are batch first:

* one environment: ``[N, *shape]`` -> ``[N]``
* several environments planned together: ``[E, N, *shape]`` -> ``[E, N]``

where ``shape`` is ``(H, A)`` for action sequences, ``(dim θ,)`` for policy parameters and ``(2,)``
for the race's terrains. An evaluator may also implement ``rollout`` returning per-step imagined
rewards (and anything it can show) for logging; it is optional and the planner never needs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor


@runtime_checkable
class Evaluator(Protocol):
    """Scores candidates ``[N, *shape]`` (or ``[E, N, *shape]``) with predicted returns ``[N]`` (``[E, N]``)."""

    shape: tuple[int, ...]
    """Trailing shape of one candidate, e.g. ``(H, A)``."""

    def evaluate(self, candidates: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class Rollout:
    """What an imagined rollout shows, batch first like the candidates it came from."""

    returns: Tensor
    """``[N]`` (or ``[E, N]``) predicted returns, the same as ``evaluate`` gives."""
    rewards: Tensor | None = None
    """``[N, H]`` (or ``[E, N, H]``) predicted reward per step, where the model has steps."""
    states: Tensor | None = None
    """``[N, H, ...]`` anything showable per step (decoded observations, frames), or None."""
    stderr: Tensor | None = None
    """``[N]`` standard error σ/√m of the return when it is a mean over m particles, or None."""


@runtime_checkable
class RolloutEvaluator(Evaluator, Protocol):
    """An evaluator that can also show its rollouts (the optional richer method)."""

    def rollout(self, candidates: Tensor) -> Rollout: ...


def batch_dims(candidates: Tensor, shape: tuple[int, ...], who: str = "evaluator") -> tuple[int, ...]:
    """Check that ``candidates`` is ``[N, *shape]`` or ``[E, N, *shape]``; return the leading dims."""
    shape = tuple(shape)
    lead = candidates.ndim - len(shape)
    if lead not in (1, 2) or tuple(candidates.shape[lead:]) != shape:
        raise ValueError(
            f"{who}: candidates must be [N, *{list(shape)}] or [E, N, *{list(shape)}], "
            f"got {list(candidates.shape)}"
        )
    return tuple(candidates.shape[:lead])


def as_tensor(x: object, like: Tensor | None = None) -> Tensor:
    """A float tensor from a scalar, array or tensor (on ``like``'s device and dtype when given)."""
    dtype = like.dtype if like is not None else torch.float32
    device = like.device if like is not None else None
    return torch.as_tensor(x, dtype=dtype, device=device)
