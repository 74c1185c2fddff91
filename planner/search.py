"""The driver that runs any optimizer against any evaluator: ``optimize(opt, evaluate, ...)``."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer

#: ``callback(iteration, candidates [N, *shape], returns [N], state)`` after every iteration; the MPC
#: controller calls it with ``[E, N, *shape]``, ``[E, N]`` and each state entry stacked to ``[E, ...]``
#: when it plans several environments together.
Callback = Callable[[int, Tensor, Tensor, dict[str, Tensor]], None]


def search_step(opts: Sequence[Optimizer], fn: Callable[[Tensor], Tensor],
                last_rows: Sequence[Tensor | None] | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """One round of ask → evaluate → tell: what ``optimize`` and the MPC controller both iterate.

    One optimizer: ``fn`` gets its candidates ``[N, *shape]`` and returns ``[N]``. Several (one per
    environment, asking equal populations): ``fn`` gets them stacked, ``[E, N, *shape]``, in one call and
    returns ``[E, N]``, row ``e`` told to optimizer ``e``. ``last_rows[e]`` (``[*shape]``, e.g. a policy's
    action sequence, or P of them ``[P, *shape]``) replaces optimizer ``e``'s last candidate (its last P),
    evaluated and told like the others (as TD-MPC2 writes its policy's samples into its candidates). Returns
    ``(candidates, returns)`` as evaluated.
    """
    asked = [opt.ask() for opt in opts]
    for e, row in enumerate(last_rows or ()):
        if row is not None:
            rows = row.reshape(-1, *asked[e].shape[1:])
            if rows.shape[0] > asked[e].shape[0]:
                raise ValueError(f"{rows.shape[0]} prior rows do not fit a population of {asked[e].shape[0]}")
            asked[e] = asked[e].clone()
            asked[e][asked[e].shape[0] - rows.shape[0]:] = rows
    sizes = {c.shape[0] for c in asked}
    if len(sizes) != 1:
        raise RuntimeError(f"the environments' optimizers asked different populations {sorted(sizes)}")
    candidates = asked[0] if len(opts) == 1 else torch.stack(asked)
    with torch.no_grad():
        returns = torch.as_tensor(fn(candidates))
    lead = tuple(candidates.shape[: 1 if len(opts) == 1 else 2])
    if tuple(returns.shape) != lead:
        raise ValueError(f"evaluator returned {list(returns.shape)} for candidates {list(candidates.shape)}, "
                         f"expected {list(lead)}")  # fmt: skip
    for opt, c, r in zip(opts, asked, [returns] if len(opts) == 1 else returns.unbind(0), strict=True):
        opt.tell(c, r)
    return candidates, returns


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
        candidates, returns = search_step([opt], fn)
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
