"""The cross-entropy method (CEM) as PlaNet plans with it, and the diagonal Gaussian it shares with iCEM and MPPI.

PlaNet (Hafner et al. 2019): sample J=1000 action sequences from N(μ, diag σ²), clip them to the
bounds, refit μ and σ to the top K=100 by predicted return, I=10 times, execute the final mean.
PlaNet starts from N(0, I) on [-1, 1] every decision; here that is ``reset()``, and ``shift()``
is the warm start (μ and σ move one step along time, the end padded with the initial values).

Every standard deviation option is a fraction of the half width of the bounds, so the same
defaults fit any box: ``init_std=1`` on [-1, 1] is PlaNet's N(0, I).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import Optimizer, top_finite


class DiagonalGaussian(Optimizer):
    """Shared machinery of the Gaussian families: ``mean`` and ``std`` ``[*shape]``, sampling, shift, state.

    Options used here: ``population``, ``init_std`` and ``min_std`` (fractions of the half width)
    and ``alpha`` (smoothing: new = α·old + (1 − α)·fit).
    """

    #: Whether shift() re-initializes std instead of shifting it. True for all three: a shifted,
    #: converged std (min_std 0) stalls a warm-started MPC (LQR toy: cost 123 vs optimum 12.1;
    #: 12.15 with the std re-initialized), as iCEM and TD-MPC2 found too.
    reset_std_on_shift: ClassVar[bool] = True

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        if not float(o["init_std"]) > 0:
            raise ValueError(f"{self.name}: init_std must be > 0, got {o['init_std']!r}")
        if not 0 <= float(o["min_std"]) <= float(o["init_std"]):
            raise ValueError(f"{self.name}: min_std must be in [0, init_std], got {o['min_std']!r}")
        if not 0 <= float(o["alpha"]) < 1:
            raise ValueError(f"{self.name}: alpha must be in [0, 1), got {o['alpha']!r}")

    @property
    def init_mean(self) -> Tensor:
        """The initial mean ``[*shape]``: the center of the box (PlaNet's 0 on [-1, 1])."""
        return self.center

    @property
    def init_std(self) -> Tensor:
        """The initial std ``[*shape]``."""
        return float(self.options["init_std"]) * self.half_width

    @property
    def min_std(self) -> Tensor:
        """The floor on std ``[*shape]``, so the search never collapses below it."""
        return float(self.options["min_std"]) * self.half_width

    def _reset(self) -> None:
        self.mean = self.init_mean.clone()
        self.std = self.init_std.clone()

    def start_at(self, x: Tensor) -> None:
        self.mean = x.to(self.mean.dtype).clone()

    def sample(self, n: int) -> Tensor:
        """``n`` draws from N(mean, diag std²), ``[n, *shape]`` (not yet clipped)."""
        return self.mean + self.std * self.randn(n)

    def refit(self, mean: Tensor, std: Tensor) -> None:
        """Move the distribution toward a fitted ``mean``/``std`` with smoothing α, std floored at ``min_std``."""
        alpha = float(self.options["alpha"])
        if alpha:
            mean, std = alpha * self.mean + (1 - alpha) * mean, alpha * self.std + (1 - alpha) * std
        self.mean = mean  # with α = 0 the fit itself: 0·old + 1·fit is the fit (NaN/inf never reach here)
        self.std = torch.maximum(std, self.min_std)

    def refit_elites(self, elites: Tensor, mean: Tensor | None = None, std: Tensor | None = None) -> None:
        """``refit`` to elites ``[k, *shape]``: their ``mean`` and ``std`` (default: the plain mean and
        population std). With one finite elite where more were asked for, the std stays as it was: a
        spread of 0 would end the search for the rest of the decision."""
        if elites.shape[0] == 1 < int(self.options["elites"]):
            self.refit(elites[0], self.std)
        else:
            self.refit(elites.mean(0) if mean is None else mean, elites.std(0, correction=0) if std is None else std)

    def _ask(self) -> Tensor:
        return self.sample(self.options["population"])

    def _solution(self) -> Tensor:
        if self.options.get("execute", "mean") == "best" and self.best_candidate is not None:
            return self.best_candidate
        return self.mean

    def _shift(self, steps: int) -> None:
        h = self.shape[0]
        self.mean = self.shift_time(self.mean, steps, self.init_mean[h - steps :])
        self.std = (
            self.init_std.clone()
            if self.reset_std_on_shift
            else self.shift_time(self.std, steps, self.init_std[h - steps :])
        )

    def _state(self) -> dict[str, Tensor]:
        return {"mean": self.mean, "std": self.std}


class CEM(DiagonalGaussian):
    """CEM with a diagonal Gaussian: refit to the top ``elites`` each iteration, execute the mean.

    Defaults are PlaNet's: ``population`` 1000, ``elites`` 100, ``iterations`` 10, ``init_std`` 1
    (N(0, I) on [-1, 1]), ``min_std`` 0 and ``alpha`` 0 (no floor, no smoothing),
    ``execute`` "mean" ("best": the best candidate told since the last reset/shift).
    The std is the elites' population std (divide by K, as PlaNet's moments do).
    Candidates with non-finite returns are never elites; with no finite return the
    distribution stays as it was, with one the mean moves to it and the std stays.
    """

    name: ClassVar[str] = "cem"
    defaults: ClassVar[dict[str, Any]] = {
        "population": 1000,
        "elites": 100,
        "iterations": 10,
        "init_std": 1.0,
        "min_std": 0.0,
        "alpha": 0.0,
        "execute": "mean",
    }

    def _check_options(self) -> None:
        super()._check_options()
        if self.options["execute"] not in ("mean", "best"):
            raise ValueError(f"{self.name}: execute must be 'mean' or 'best', got {self.options['execute']!r}")

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        elites, _ = top_finite(candidates, returns, self.options["elites"])
        if elites.shape[0]:
            self.refit_elites(elites)
