"""Receding-horizon control: plan a sequence of H actions, execute the first, plan again.

``MPC`` holds one optimizer per environment (all alike, seeded apart) over action sequences of
shape ``(H, A)`` and plans all environments in one batch: every iteration it asks each optimizer,
stacks the candidates into ``[E, N, H, A]`` (``[N, H, A]`` when there is one environment, so a
single-state evaluator works unchanged), calls the evaluator once and hands row ``e`` of the
``[E, N]`` returns to optimizer ``e``. Row ``e`` of the candidates belongs to environment ``e``;
the evaluator must roll it out from environment ``e``'s state (the alignment PlaNet's batched
planner got wrong).

Between decisions each optimizer is warm-started by shifting its plan one step (``warm_start``)
or re-initialized (as PlaNet does). Re-initializing keeps the optimizer's random stream running
(initial populations are drawn from it too), so successive decisions do not replay the same
samples; ``reset()`` between episodes rewinds everything to the seeds, so an episode replays exactly.

Non-finite returns (a diverged model, an unstable simulation) count as the worst in every
optimizer. If a decision's whole search saw no finite return for an environment, its optimizer's
solution means nothing: that environment executes its previous plan shifted one step (the middle of
the bounds when there is none), its optimizer is re-initialized, and a RuntimeWarning is issued
(once per controller).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer
from planner.search import Callback, search_step


@dataclass(frozen=True)
class Plan:
    """What the last decision planned (leading ``E`` only with several environments)."""

    solution: Tensor
    """``[E?, H, A]`` each optimizer's solution after the last iteration; ``action`` is its first step plus noise."""
    action: Tensor
    """``[E?, A]`` the action returned, exploration noise included."""
    best_return: Tensor
    """``[E?]`` the best return told during this decision's search."""
    evaluations: int
    """Candidates evaluated per environment during this decision."""
    iterations: int
    """Iterations run."""
    time_ms: float
    """Wall time of the decision in milliseconds."""
    fallback: Tensor | None = None
    """``[E?]`` bool: True where no candidate had a finite return, so ``solution`` is the previous plan
    shifted (or the bounds' middle) rather than the optimizer's."""


class MPC:
    """Model-predictive control over ``envs`` environments with optimizers of shape ``(H, A)``.

    Args:
        make_optimizer: builds environment ``e``'s optimizer as ``make_optimizer(e)`` (give each a
            different seed); or one ``Optimizer`` when ``envs == 1``.
        envs: environments planned together (E).
        iterations: iterations per decision; None uses the optimizer's own default.
        warm_start: shift each plan by one step after acting (else re-initialize every decision).
        noise_std: standard deviation of Gaussian exploration noise added to the executed action,
            which is then clipped to the bounds again.
        seed: seeds the exploration noise.
        prior: called at the start of every decision (one environment only): an action sequence
            ``[H, A]`` (e.g. a policy's rollout from the current state), P of them ``[P, H, A]``, or None.
            They become the last candidates of the decision's first batch, and families with a data-space
            mean (CEM, iCEM, MPPI, rank ES) start their distribution at the first (``Optimizer.start_at``).
        prior_start: False keeps the prior as candidates only: the distribution starts where it would
            without one (the warm start's shifted plan), as TD-MPC2 mixes its policy's samples in.
        prior_every: the prior's rows go among the candidates of every iteration, not only the first
            (TD-MPC2's).
    """

    def __init__(
        self,
        make_optimizer: Callable[[int], Optimizer] | Optimizer,
        envs: int = 1,
        iterations: int | None = None,
        warm_start: bool = True,
        noise_std: float = 0.0,
        seed: int = 0,
        prior: Callable[[], Tensor | None] | None = None,
        prior_start: bool = True,
        prior_every: bool = False,
    ) -> None:
        if envs < 1:
            raise ValueError(f"envs must be >= 1, got {envs}")
        if isinstance(make_optimizer, Optimizer):
            if envs != 1:
                raise ValueError(f"one Optimizer instance plans one environment; pass a factory for envs={envs}")
            self.optimizers = [make_optimizer]
        else:
            self.optimizers = [make_optimizer(e) for e in range(envs)]
        first = self.optimizers[0]
        if len(first.shape) != 2:
            raise ValueError(f"MPC plans action sequences of shape (H, A); the optimizer has shape {list(first.shape)}")
        for e, opt in enumerate(self.optimizers):
            same = opt.shape == first.shape and torch.equal(opt.low, first.low) and torch.equal(opt.high, first.high)
            if type(opt) is not type(first) or not same:
                raise ValueError(f"environment {e}'s optimizer differs from environment 0's in type, shape or bounds")
        if iterations is not None and iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if not noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        if prior is not None and envs != 1:
            raise ValueError(f"a prior plans one environment, this MPC plans {envs}")
        self.prior, self.prior_start, self.prior_every = prior, bool(prior_start), bool(prior_every)
        self.envs = envs
        self.iterations = iterations
        self.warm_start = warm_start
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.generator = torch.Generator(device=first.device)
        self.reset()

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, A)``."""
        h, a = self.optimizers[0].shape
        return h, a

    def reset(self) -> None:
        """Start an episode: every optimizer and the noise back to their seeds."""
        for opt in self.optimizers:
            opt.reset()
        self.generator.manual_seed(self.seed)
        self.last_plan: Plan | None = None
        self._previous: Tensor | None = None  # [E, H, A] the plans executed last decision
        if not hasattr(self, "_warned"):
            self._warned = False  # once per controller, not per episode

    def act(self, evaluator: object, callback: Callback | None = None) -> Tensor:
        """Plan every environment and return the first actions, ``[A]`` (one env) or ``[E, A]``.

        ``evaluator`` is an ``Evaluator`` (or a callable) taking ``[N, H, A]`` -> ``[N]`` when
        ``envs == 1`` and ``[E, N, H, A]`` -> ``[E, N]`` otherwise; it is bound to the current states.
        """
        start = time.perf_counter()
        shape = getattr(evaluator, "shape", None)  # an Evaluator says what it scores; a bare callable does not
        if shape is not None and tuple(shape) != self.shape:
            raise ValueError(f"the evaluator scores candidates of shape {list(shape)}, the MPC plans "
                             f"{list(self.shape)} (H, A): give both the same horizon")  # fmt: skip
        fn = evaluator.evaluate if hasattr(evaluator, "evaluate") else evaluator
        iterations = self.optimizers[0].iterations if self.iterations is None else self.iterations
        before = self.optimizers[0].evaluations
        finite = torch.zeros(self.envs, dtype=torch.bool, device=self.generator.device)  # [E] any finite return?
        prior = self._prior_row()
        for i in range(iterations):
            candidates, returns = search_step(self.optimizers, fn, [prior] if i == 0 or self.prior_every else None)
            finite |= torch.isfinite(returns.reshape(self.envs, -1)).any(1).to(finite.device)
            if callback is not None:
                callback(i, candidates, returns, self._states())
        solution = torch.stack([opt.solution() for opt in self.optimizers])  # [E, H, A]
        fallback = ~finite
        if fallback.any():
            solution[fallback] = self._fallback_plans()[fallback]
            if not self._warned:
                self._warned = True
                warnings.warn(
                    f"MPC: no candidate had a finite return (NaN/inf from the model or the environment) for "
                    f"environment(s) {fallback.nonzero().flatten().tolist()}; executing the previous plan "
                    "shifted instead (warned once per controller)",
                    RuntimeWarning,
                    stacklevel=2,
                )
        self._previous = solution.clone()
        action = solution[:, 0]
        if self.noise_std > 0:
            noise = torch.randn(action.shape, generator=self.generator, device=action.device) * self.noise_std
            opt = self.optimizers[0]
            action = torch.maximum(torch.minimum(action + noise, opt.high[0]), opt.low[0])
        best = torch.tensor([opt.best_return for opt in self.optimizers])
        evaluations = self.optimizers[0].evaluations - before
        for e, opt in enumerate(self.optimizers):
            if self.warm_start and not fallback[e]:
                opt.shift(1)
            else:
                opt.reinitialize()
        squeeze = (lambda x: x[0]) if self.envs == 1 else (lambda x: x)
        self.last_plan = Plan(
            solution=squeeze(solution),
            action=squeeze(action).clone(),
            best_return=squeeze(best),
            evaluations=evaluations,
            iterations=iterations,
            time_ms=(time.perf_counter() - start) * 1000,
            fallback=squeeze(fallback),
        )
        return squeeze(action)

    def _prior_row(self) -> Tensor | None:
        """This decision's prior plan ``[H, A]`` (or plans ``[P, H, A]``), clipped, with the optimizer's start moved
        there (or None)."""
        if self.prior is None:
            return None
        prior = self.prior()
        if prior is None:
            return None
        opt = self.optimizers[0]
        prior = opt.clip(torch.as_tensor(prior, dtype=torch.float32, device=opt.device))
        assert tuple(prior.shape[-2:]) == opt.shape and prior.ndim in (2, 3), (
            f"prior must be {list(opt.shape)} or [P, {', '.join(map(str, opt.shape))}], got {list(prior.shape)}"
        )
        if self.prior_start:
            opt.start_at(prior if prior.ndim == 2 else prior[0])
        return prior

    def _fallback_plans(self) -> Tensor:
        """``[E, H, A]``: last decision's plans shifted one step (end padded with the bounds' middle), or
        the middle of the bounds at an episode's first decision."""
        opt = self.optimizers[0]
        center = opt.center.expand(self.envs, *opt.shape).clone()
        if self._previous is None:
            return center
        return torch.cat([self._previous[:, 1:], center[:, -1:]], dim=1)

    def _states(self) -> dict[str, Tensor]:
        if self.envs == 1:
            return self.optimizers[0].state
        states = [opt.state for opt in self.optimizers]
        return {k: torch.stack([s[k] for s in states]) for k in states[0]}
