"""The driver that runs any optimizer against any evaluator: ``optimize(opt, evaluate, ...)``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer

#: ``callback(iteration, candidates [N, *shape], returns [N], state)`` after every iteration.
Callback = Callable[[int, Tensor, Tensor, dict[str, Tensor]], None]


@dataclass
class SearchResult:
    """What one search found."""

    solution: Tensor
    """``[*shape]`` the plan the optimizer would execute."""
    best_return: float
    """The best finite return told during the search (-inf if none was finite)."""
    best_candidate: Tensor | None
    """``[*shape]`` the candidate that earned ``best_return``."""
    evaluations: int
    """Candidates evaluated in this search."""
    history: list[dict[str, float]] = field(default_factory=list)
    """Per iteration: ``iteration``, ``best`` and ``mean`` of its finite returns, ``best_so_far``."""


def optimize(
    opt: Optimizer,
    evaluate: Callable[[Tensor], Tensor] | object,
    iterations: int | None = None,
    callback: Callback | None = None,
) -> SearchResult:
    """Run ``iterations`` rounds of ask → evaluate → tell (None: the optimizer's own default).

    ``evaluate`` is a callable ``[N, *shape] -> [N]`` or an object with an ``evaluate`` method (an
    ``Evaluator``). The optimizer's best-so-far covers only this search's candidates when the
    optimizer was reset or shifted before; it is not reset here, so a search can be resumed.
    """
    fn = evaluate.evaluate if hasattr(evaluate, "evaluate") else evaluate
    iterations = opt.iterations if iterations is None else int(iterations)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    start = opt.evaluations
    history: list[dict[str, float]] = []
    for i in range(iterations):
        candidates = opt.ask()
        with torch.no_grad():
            returns = fn(candidates)
        if tuple(returns.shape) != (candidates.shape[0],):
            raise ValueError(f"evaluate returned {list(returns.shape)}, expected [{candidates.shape[0]}]")
        opt.tell(candidates, returns)
        finite = returns[torch.isfinite(returns)]
        history.append(
            {
                "iteration": i,
                "best": float(finite.max()) if finite.numel() else float("-inf"),
                "mean": float(finite.mean()) if finite.numel() else float("nan"),
                "best_so_far": opt.best_return,
            }
        )
        if callback is not None:
            callback(i, candidates, returns, opt.state)
    return SearchResult(
        solution=opt.solution(),
        best_return=opt.best_return,
        best_candidate=opt.best_candidate,
        evaluations=opt.evaluations - start,
        history=history,
    )
