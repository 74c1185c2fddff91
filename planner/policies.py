"""Parametric feedback policies for policy-space search (Kochenderfer, Wheeler & Wray, ch. 10).

A policy maps an observation vector to an action within bounds through a flat parameter vector θ
of known size ``dim``, so a population of P policies is one tensor ``[P, dim]`` and every
registered optimizer searches it unchanged. Both kinds squash their output with tanh into the box::

    ô = (o − mean) / std                     observation normalization (fixed at construction)
    linear:  a = mid + half · tanh(W ô + b)                      θ = [W (A×D), b (A)]
    mlp:     a = mid + half · tanh(W₂ tanh(W₁ ô + b₁) + b₂)       θ = [W₁ (K×D), b₁ (K), W₂ (A×K), b₂ (A)]

with ``mid``/``half`` the middle and half width of the action box, so θ = 0 is the box's middle.
``act(theta [P, dim], obs [P, M, D]) -> [P, M, A]`` evaluates P policies on M observations each
(policy p sees only row p). Computation runs in the observations' dtype.

``Policy.to_dict`` / ``make_policy`` turn a policy into plain data and back; the files are written
and read in ``world_model.policy_files`` (this package writes no files).

A policy's imagined action sequence becomes a planning prior through ``MPC(prior=...)``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor

KINDS = ("linear", "mlp")


class Policy:
    """Shared parts: bounds, normalization, shape checks and the file dict. Subclasses define ``dim`` and ``_raw``.

    Args:
        obs_dim: D, the observation vector's width.
        low, high: action bounds ``[A]`` (scalars broadcast to ``action_dim``).
        obs_mean, obs_std: normalization ``[D]`` (default 0 and 1); std is floored at 1e-6.
        action_dim: A; inferred from ``low``/``high`` when they are vectors.
    """

    kind: ClassVar[str] = ""

    def __init__(
        self,
        obs_dim: int,
        low: float | Tensor | list[float],
        high: float | Tensor | list[float],
        obs_mean: Tensor | list[float] | None = None,
        obs_std: Tensor | list[float] | None = None,
        action_dim: int | None = None,
    ) -> None:
        if isinstance(obs_dim, bool) or not isinstance(obs_dim, int) or obs_dim < 1:
            raise ValueError(f"obs_dim must be a positive integer, got {obs_dim!r}")
        low_t = torch.as_tensor(low, dtype=torch.float64).reshape(-1)
        high_t = torch.as_tensor(high, dtype=torch.float64).reshape(-1)
        a = action_dim if action_dim is not None else max(low_t.numel(), high_t.numel())
        self.obs_dim, self.action_dim = int(obs_dim), int(a)
        self.low = torch.broadcast_to(low_t, (self.action_dim,)).clone()
        self.high = torch.broadcast_to(high_t, (self.action_dim,)).clone()
        if not (torch.isfinite(self.low).all() and torch.isfinite(self.high).all() and (self.low < self.high).all()):
            raise ValueError(f"action bounds must be finite with low < high, got {self.low.tolist()}, "
                             f"{self.high.tolist()}")
        mean = torch.zeros(obs_dim) if obs_mean is None else torch.as_tensor(obs_mean, dtype=torch.float64)
        std = torch.ones(obs_dim) if obs_std is None else torch.as_tensor(obs_std, dtype=torch.float64)
        if tuple(mean.shape) != (obs_dim,) or tuple(std.shape) != (obs_dim,):
            raise ValueError(f"obs_mean and obs_std must be [{obs_dim}], got {list(mean.shape)}, {list(std.shape)}")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError("obs_mean and obs_std must be finite, std > 0")
        self.obs_mean = mean.to(torch.float64)
        self.obs_std = std.to(torch.float64).clamp_min(1e-6)

    @property
    def dim(self) -> int:
        """Size of θ."""
        raise NotImplementedError

    def _raw(self, theta: Tensor, x: Tensor) -> Tensor:
        """Pre-squash outputs ``[P, M, A]`` of θ ``[P, dim]`` on normalized observations ``[P, M, D]``."""
        raise NotImplementedError

    def act(self, theta: Tensor, obs: Tensor) -> Tensor:
        """Actions ``[P, M, A]`` of P policies θ ``[P, dim]`` on observations ``[P, M, D]`` (row p to policy p)."""
        assert theta.ndim == 2 and theta.shape[1] == self.dim, (
            f"{self.kind} policy: theta must be [P, {self.dim}], got {list(theta.shape)}"
        )
        assert obs.ndim == 3 and obs.shape[0] == theta.shape[0] and obs.shape[2] == self.obs_dim, (
            f"{self.kind} policy: obs must be [P={theta.shape[0]}, M, {self.obs_dim}], got {list(obs.shape)}"
        )
        dtype = obs.dtype if obs.is_floating_point() else torch.float32
        obs = obs.to(dtype)
        x = (obs - self.obs_mean.to(obs)) / self.obs_std.to(obs)
        mid = ((self.high + self.low) / 2).to(obs)
        half = ((self.high - self.low) / 2).to(obs)
        return mid + half * torch.tanh(self._raw(theta.to(obs), x))

    def act_one(self, theta: Tensor, obs: Any) -> Tensor:
        """One policy ``[dim]`` on one observation ``[D]`` -> action ``[A]`` (float32), e.g. in the real env."""
        o = torch.as_tensor(obs, dtype=torch.float32).reshape(1, 1, -1)
        return self.act(torch.as_tensor(theta, dtype=torch.float32).reshape(1, -1), o)[0, 0]

    def zeros(self) -> Tensor:
        """θ = 0 ``[dim]``: the box's middle action everywhere."""
        return torch.zeros(self.dim)

    def to_dict(self) -> dict[str, Any]:
        """The policy's description as plain data (θ not included)."""
        return {
            "kind": self.kind,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "obs_mean": self.obs_mean.tolist(),
            "obs_std": self.obs_std.tolist(),
            "hidden": getattr(self, "hidden", None),
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}(obs_dim={self.obs_dim}, action_dim={self.action_dim}, dim={self.dim})"


class LinearPolicy(Policy):
    """``a = mid + half · tanh(W ô + b)``; θ = ``[W.flatten() (A·D), b (A)]``, ``dim = A·(D + 1)``."""

    kind: ClassVar[str] = "linear"

    @property
    def dim(self) -> int:
        return self.action_dim * (self.obs_dim + 1)

    def _raw(self, theta: Tensor, x: Tensor) -> Tensor:
        a, d = self.action_dim, self.obs_dim
        W = theta[:, : a * d].reshape(-1, a, d)
        b = theta[:, a * d :]
        return torch.einsum("pmd,pad->pma", x, W) + b[:, None, :]


class MLPPolicy(Policy):
    """One hidden tanh layer of ``hidden`` units; θ = ``[W₁ (K·D), b₁ (K), W₂ (A·K), b₂ (A)]``.

    Args:
        hidden: K, the hidden width (default 16); the rest as ``Policy``.
    """

    kind: ClassVar[str] = "mlp"

    def __init__(self, obs_dim: int, low: Any, high: Any, obs_mean: Any = None, obs_std: Any = None,
                 action_dim: int | None = None, hidden: int = 16) -> None:  # fmt: skip
        super().__init__(obs_dim, low, high, obs_mean, obs_std, action_dim)
        if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 1:
            raise ValueError(f"hidden must be a positive integer, got {hidden!r}")
        self.hidden = int(hidden)

    @property
    def dim(self) -> int:
        k, a, d = self.hidden, self.action_dim, self.obs_dim
        return k * d + k + a * k + a

    def _raw(self, theta: Tensor, x: Tensor) -> Tensor:
        k, a, d = self.hidden, self.action_dim, self.obs_dim
        sizes = [k * d, k, a * k, a]
        w1, b1, w2, b2 = torch.split(theta, sizes, dim=1)
        h = torch.tanh(torch.einsum("pmd,pkd->pmk", x, w1.reshape(-1, k, d)) + b1[:, None, :])
        return torch.einsum("pmk,pak->pma", h, w2.reshape(-1, a, k)) + b2[:, None, :]


def make_policy(kind: str, obs_dim: int, low: Any, high: Any, obs_mean: Any = None, obs_std: Any = None,
                hidden: int = 16) -> Policy:  # fmt: skip
    """A ``linear`` or ``mlp`` policy (``hidden`` applies to mlp only)."""
    if kind == "linear":
        return LinearPolicy(obs_dim, low, high, obs_mean, obs_std)
    if kind == "mlp":
        return MLPPolicy(obs_dim, low, high, obs_mean, obs_std, hidden=hidden)
    raise ValueError(f"unknown policy kind {kind!r}; choose from: {', '.join(KINDS)}")




# ---------------------------------------------------------------------- prior candidates for MPC
def discount_weights(horizon: int, discount: float, like: Tensor | None = None) -> Tensor:
    """``[γ^0, ..., γ^{T-1}]`` as a float64 tensor (on ``like``'s device)."""
    if not 0.0 < discount <= 1.0 or math.isnan(discount):
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    device = like.device if like is not None else None
    return discount ** torch.arange(int(horizon), dtype=torch.float64, device=device)
