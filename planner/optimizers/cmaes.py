"""CMA-ES: full-covariance evolution strategy with cumulative step-size adaptation.

Follows Hansen's tutorial ("The CMA Evolution Strategy: A Tutorial", arXiv 1604.00772) with
positive recombination weights only (no active/negative update): log-rank weights, μ_eff, c_σ,
d_σ, c_c, c_1, c_μ, the evolution paths p_σ and p_c, rank-1 and rank-μ covariance updates, and the
step-size path compared with E‖N(0, I)‖. Written for maximization: candidates are ranked by
*descending* return, which is all that changes from the minimization formulas.

Coordinates. The search runs in a normalized coordinate ``u`` where the box maps to ``[-1, 1]^d``
(``x = center + half_width · u``), so ``sigma0`` is relative to the half-width of every axis and
one isotropic start suits boxes with unequal sides. The mean starts at the center (``u = 0``).

Bounds. Asked samples are clipped into the box (by the base class) and ``tell`` updates from the
*clipped* candidates it is given: the steps ``y = (u − m) / σ`` are those of the clipped points, so
the mean, paths and covariance all describe points that were actually evaluated. The cost is that
heavy clipping shortens steps and biases σ down; with the optimum inside the box this is rare.

Numerics. Internal state is float64; candidates are returned in the bounds' dtype. The
eigendecomposition is refreshed lazily (every ``1 / (10 d (c_1 + c_μ))`` generations, at least
every generation for small d) as in the tutorial. σ is capped so the widest axis of the sampling
distribution is at most the box's full width (2 in ``u``): beyond that almost every sample is
clipped onto a face and more spread carries no information. For long stagnation, C's overall
scale is moved into σ when it drifts outside [1e-8, 1e8] (σ²C unchanged), σ has a floor of 1e-20
and one generation changes σ by at most a factor e.

Solution: the distribution mean (the standard CMA-ES estimate; the best candidate ever told is
kept by the base class as ``best_candidate``).

Warm start (``shift`` for ``(H, A)``-shaped candidates): the mean, ``p_c`` and the covariance
blocks are moved forward along the time axis; the new tail gets the center as its mean, no
correlation with the rest and the initial variance ``sigma0²`` (in units of the current σ);
``p_σ`` is reset to zero and the generation count restarts for the ``h_σ`` correction.

Non-finite returns rank last and are never given weight: the update uses the best
``min(elites, #finite)`` candidates with their weights renormalized; a batch with no finite return
changes nothing.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

from planner.optimizers.base import SIGMA_MIN, Optimizer

# SIGMA_MIN floors σ in normalized units (float32 resolves ~1e-7), so steps (u − m) / σ stay finite.


class CMAES(Optimizer):
    """Covariance matrix adaptation evolution strategy over candidates ``[N, *shape]``.

    Options:
        population: λ, samples per generation (default ``4 + floor(3 ln d)``, at least 2).
        elites: μ, samples recombined (default ``population // 2``).
        iterations: generations per ``optimize`` call (default 30).
        sigma0: initial step size relative to the box's half-width (default 0.3).
    """

    name: ClassVar[str] = "cmaes"
    defaults: ClassVar[dict[str, Any]] = {"population": None, "elites": None, "iterations": 30, "sigma0": 0.3}

    def _check_options(self) -> None:
        o = self.options
        d = math.prod(self.shape)
        if o["population"] is None:
            o["population"] = 4 + int(3 * math.log(d))
        if o["elites"] is None and isinstance(o["population"], int):
            o["elites"] = max(1, o["population"] // 2)
        super()._check_options()
        if o["population"] < 2:
            raise ValueError(f"{self.name}: population must be >= 2 to rank samples, got {o['population']}")
        sigma0 = o["sigma0"]
        if isinstance(sigma0, bool) or not isinstance(sigma0, (int, float)) or not 0 < sigma0 < math.inf:
            raise ValueError(f"{self.name}: sigma0 must be a positive number, got {sigma0!r}")

    # ----------------------------------------------------------------- strategy constants
    def _constants(self) -> None:
        n = self.dim = math.prod(self.shape)
        mu = self.options["elites"]
        w = math.log(mu + 0.5) - torch.log(torch.arange(1, mu + 1, dtype=torch.float64))
        self.weights = w / w.sum()
        self.mueff = float(1.0 / (self.weights**2).sum())
        me = self.mueff
        self.c_sigma = (me + 2) / (n + me + 5)
        self.d_sigma = 1 + 2 * max(0.0, math.sqrt((me - 1) / (n + 1)) - 1) + self.c_sigma
        self.c_c = (4 + me / n) / (n + 4 + 2 * me / n)
        self.c_1 = 2 / ((n + 1.3) ** 2 + me)
        self.c_mu = min(1 - self.c_1, 2 * (me - 2 + 1 / me) / ((n + 2) ** 2 + me))
        self.chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
        self.eigen_gap = max(1, int(1 / (10 * n * (self.c_1 + self.c_mu))))
        self.sigma_max = 2.0  # widest sampling axis ≤ the box's full width in u

    # ----------------------------------------------------------------- template
    def _reset(self) -> None:
        self._constants()
        n = self.dim
        f64 = {"dtype": torch.float64, "device": self.device}
        self.mean = torch.zeros(n, **f64)  # in u, the normalized box [-1, 1]^d
        self.sigma = float(self.options["sigma0"])
        self.cov = torch.eye(n, **f64)
        self.p_sigma = torch.zeros(n, **f64)
        self.p_c = torch.zeros(n, **f64)
        self.generation = 0
        self._eigen()

    def _eigen(self) -> None:
        """B, D (axis lengths) and C^{-1/2} from the current covariance."""
        self.cov = (self.cov + self.cov.T) / 2
        evals, self.B = torch.linalg.eigh(self.cov)
        self.D = evals.clamp_min(0.0).sqrt()
        scale = float(self.D.max())
        if not 1e-8 < scale < 1e8:
            # Move C's overall scale into σ (σ²C, hence the distribution, is unchanged) so that a
            # long stagnation cannot underflow C or overflow C^{-1/2}.
            self.cov, self.D, self.p_c = self.cov / scale**2, self.D / scale, self.p_c / scale
            self.sigma *= scale
        self.D = self.D.clamp_min(1e-12)
        self.inv_sqrt_cov = (self.B / self.D) @ self.B.T
        self.eigen_generation = self.generation
        self.sigma = min(self.sigma, self.sigma_max / float(self.D.max()))

    def _to_u(self, x: Tensor) -> Tensor:
        """Candidates ``[N, *shape]`` → normalized ``[N, d]`` float64."""
        hw, c = self.half_width.double(), self.center.double()
        return ((x.double() - c) / hw).reshape(x.shape[0], self.dim)

    def _from_u(self, u: Tensor) -> Tensor:
        """Normalized ``[..., d]`` → candidates ``[..., *shape]`` in the bounds' dtype."""
        x = self.center.double() + self.half_width.double() * u.reshape(*u.shape[:-1], *self.shape)
        return x.to(self.low.dtype)

    def _ask(self) -> Tensor:
        lam = self.options["population"]
        z = self.randn(lam).reshape(lam, self.dim).double()
        y = z @ (self.B * self.D).T  # ~ N(0, C)
        return self._from_u(self.mean + self.sigma * y)

    def _tell(self, candidates: Tensor, returns: Tensor) -> None:
        finite = torch.isfinite(returns)
        k = min(self.options["elites"], int(finite.sum()))
        if k == 0:
            return
        order = torch.sort(returns, descending=True, stable=True).indices[:k]
        w = self.weights[:k] / self.weights[:k].sum()
        mueff = float(1.0 / (w**2).sum())
        y = (self._to_u(candidates)[order] - self.mean) / self.sigma  # [k, d], steps of the clipped points
        y_w = w @ y

        self.mean = self.mean + self.sigma * y_w
        cs, cc, c1, cmu = self.c_sigma, self.c_c, self.c_1, self.c_mu
        self.p_sigma = (1 - cs) * self.p_sigma + math.sqrt(cs * (2 - cs) * mueff) * (self.inv_sqrt_cov @ y_w)
        norm_ps = float(self.p_sigma.norm())
        self.generation += 1
        h_sigma = norm_ps / math.sqrt(1 - (1 - cs) ** (2 * self.generation)) < (1.4 + 2 / (self.dim + 1)) * self.chi_n
        self.p_c = (1 - cc) * self.p_c + float(h_sigma) * math.sqrt(cc * (2 - cc) * mueff) * y_w
        delta_h = (1 - float(h_sigma)) * cc * (2 - cc)
        rank_mu = (y.T * w) @ y
        self.cov = (1 + c1 * delta_h - c1 - cmu) * self.cov + c1 * torch.outer(self.p_c, self.p_c) + cmu * rank_mu
        # The exponent is capped at 1 (σ at most × e per generation) so a path blown up by
        # float32 quantization of nearly equal candidates cannot overflow; σ has a floor far below
        # float32 resolution so steps stay computable.
        self.sigma *= math.exp(min(1.0, cs / self.d_sigma * (norm_ps / self.chi_n - 1)))
        self.sigma = max(self.sigma, SIGMA_MIN)
        if self.generation - self.eigen_generation >= self.eigen_gap:
            self._eigen()
        else:
            self.sigma = min(self.sigma, self.sigma_max / float(self.D.max()))

    def _solution(self) -> Tensor:
        return self._from_u(self.mean)

    def _shift(self, steps: int) -> None:
        h = self.shape[0]
        r = self.dim // h
        keep = (h - steps) * r
        self.mean = self.shift_time(self.mean.view(h, r), steps, 0.0).reshape(-1)
        self.p_c = self.shift_time(self.p_c.view(h, r), steps, 0.0).reshape(-1)
        # Flattening is time-major, so dropping the first `steps` time steps drops the first rows/cols.
        cov = torch.zeros_like(self.cov)
        cov[:keep, :keep] = self.cov[steps * r :, steps * r :]
        tail = torch.arange(keep, self.dim, device=self.device)
        cov[tail, tail] = (float(self.options["sigma0"]) / self.sigma) ** 2
        self.cov = cov
        self.p_sigma = torch.zeros_like(self.p_sigma)
        self.generation = 0
        self._eigen()

    def _state(self) -> dict[str, Tensor]:
        """``mean [*shape]`` (the box's coordinates), ``sigma []`` (relative to the half-width),
        ``cov_diag [*shape]`` (sampling variance per coordinate, box units²)."""
        var_u = self.sigma**2 * torch.diagonal(self.cov)
        cov_diag = var_u.reshape(self.shape) * self.half_width.double() ** 2
        return {
            "mean": self._from_u(self.mean),
            "sigma": torch.tensor(self.sigma, dtype=self.low.dtype, device=self.device),
            "cov_diag": cov_diag.to(self.low.dtype),
        }
