"""Improved CEM (iCEM, Pinneri et al. 2020): CEM made sample-efficient for planning.

Over CEM it adds: colored noise along time (power spectrum ∝ 1/f^β), a fraction of the elites
kept between iterations and shifted to the next decision, a population that shrinks by a factor
per iteration (floor 2×elites), the mean as a candidate in the last iteration, execution of the
best candidate, and a smoothed update. Every ``ask`` gives exactly the iteration's population,
kept elites and the mean included, so the evaluation budget is what the schedule says.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import top_finite
from planner.optimizers.cem import DiagonalGaussian


def colored_noise(
    n: int, shape: tuple[int, ...], beta: float, generator: torch.Generator, device: torch.device | str = "cpu"
) -> Tensor:
    """Gaussian noise ``[n, *shape]`` with unit variance whose power along axis 0 of ``shape`` is ∝ 1/f^β.

    β = 0 is white noise; larger β puts more power at low frequencies (smoother sequences).
    Made in the frequency domain: random complex amplitudes scaled by f^(-β/2) (the zero
    frequency takes the lowest nonzero one, 1/T, so it stays finite), then an inverse real FFT,
    divided by the exact standard deviation that scaling gives, so every entry is N(0, 1).
    """
    t, rest = shape[0], tuple(shape[1:])
    freqs = torch.fft.rfftfreq(t, device=device)
    freqs[0] = 1.0 / t
    scale = freqs.pow(-beta / 2)  # [F]
    f = freqs.shape[0]
    real = torch.randn(n, f, *rest, generator=generator, device=device)
    imag = torch.randn(n, f, *rest, generator=generator, device=device)
    imag[:, 0] = 0  # the zero frequency is real ...
    if t % 2 == 0:
        imag[:, -1] = 0  # ... and so is the Nyquist frequency of an even length
    # Var of each output entry: (1/T²)·(s₀² + 4·Σ s_k² over the complex bins + s_Nyq²).
    weight = torch.full((f,), 4.0, device=device)
    weight[0] = 1.0
    if t % 2 == 0:
        weight[-1] = 1.0
    std = torch.sqrt((weight * scale**2).sum()) / t
    scale = scale.view(1, f, *([1] * len(rest)))
    spectrum = torch.complex(real * scale, imag * scale)
    return torch.fft.irfft(spectrum, n=t, dim=1) / std


class ICEM(DiagonalGaussian):
    """iCEM over candidates ``[N, *shape]``; colored noise along axis 0 when ``shape`` is ``(H, A)``.

    Defaults: ``population`` 300, ``elites`` 30, ``iterations`` 4 (the schedule 300, 240, 192, 153
    is 885 evaluations per decision, ~11× fewer than PlaNet's 10 000, inside the paper's claimed
    2.7–22× saving; ``N=300, I=6`` CEM with the true model scored 841 on cartpole-swingup here),
    ``beta`` 2.0 (the paper's default range is 2–3; 0.25 suits cheetah and cartpole),
    ``keep_elites`` 0.3, ``decay`` 1.25, ``alpha`` 0.1, ``init_std`` 0.5 (the paper's 0.5 on
    [-1, 1]; a fraction of the half width), ``min_std`` 0. The solution is the best candidate told
    since the last reset/shift (the mean before any). ``shift`` moves the mean and the kept elites
    along time (their new last steps drawn fresh from the initial distribution) and, as in the
    paper, re-initializes the std. Flat shapes have no time axis: their noise is white.
    """

    name: ClassVar[str] = "icem"
    defaults: ClassVar[dict[str, Any]] = {
        "population": 300,
        "elites": 30,
        "iterations": 4,
        "beta": 2.0,
        "keep_elites": 0.3,
        "decay": 1.25,
        "alpha": 0.1,
        "init_std": 0.5,
        "min_std": 0.0,
    }
    reset_std_on_shift: ClassVar[bool] = True

    def _check_options(self) -> None:
        super()._check_options()
        o = self.options
        if not (isinstance(o["beta"], (int, float)) and math.isfinite(o["beta"]) and o["beta"] >= 0):
            raise ValueError(f"{self.name}: beta must be a finite number >= 0, got {o['beta']!r}")
        if not 0 <= float(o["keep_elites"]) <= 1:
            raise ValueError(f"{self.name}: keep_elites must be in [0, 1], got {o['keep_elites']!r}")
        if not float(o["decay"]) >= 1:
            raise ValueError(f"{self.name}: decay must be >= 1, got {o['decay']!r}")

    def _reset(self) -> None:
        super()._reset()
        self.iteration = 0
        self.elites = torch.empty(0, *self.shape, device=self.device)  # [≤K, *shape], best first

    def population_at(self, iteration: int) -> int:
        """Candidates asked at ``iteration`` (0-based): ``population / decay^i``, at least 2×elites."""
        o = self.options
        decay, floor = float(o["decay"]), 2 * o["elites"]
        if iteration * math.log(decay) > math.log(o["population"]):  # below one: decay^i would overflow later
            return floor
        return max(int(o["population"] / decay**iteration), floor)

    def noise(self, n: int) -> Tensor:
        """Unit-variance noise ``[n, *shape]``: colored along time for ``(H, A)``, white for flat shapes."""
        if len(self.shape) < 2:
            return self.randn(n)
        return colored_noise(n, self.shape, float(self.options["beta"]), self.generator, self.device)

    def _ask(self) -> Tensor:
        size = self.population_at(self.iteration)
        kept = self.elites[: int(self.options["keep_elites"] * self.options["elites"])]
        last = self.iteration >= self.iterations - 1
        fresh = self.mean + self.std * self.noise(size - kept.shape[0] - int(last))
        parts = [fresh, kept] + ([self.mean.unsqueeze(0)] if last else [])
        return torch.cat(parts, 0)

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        self.iteration += 1
        elites, _ = top_finite(candidates, returns, self.options["elites"])
        if elites.shape[0]:
            self.elites = elites.clone()
            self.refit_elites(elites)

    def _solution(self) -> Tensor:
        return self.mean if self.best_candidate is None else self.best_candidate

    def _shift(self, steps: int) -> None:
        super()._shift(steps)
        h = self.shape[0]
        if self.elites.shape[0]:
            k = self.elites.shape[0]
            tail = self.init_mean[h - steps :] + self.init_std[h - steps :] * self.randn(k)[:, :steps]
            self.elites = self.shift_time(self.elites, steps, tail.transpose(0, 1), axis=1)

    def shift(self, steps: int = 1) -> None:
        """Warm start for the next decision (see ``Optimizer.shift``); the iteration schedule restarts."""
        super().shift(steps)
        self.iteration = 0

    def _state(self) -> dict[str, Tensor]:
        return {**super()._state(), "elites": self.elites}
