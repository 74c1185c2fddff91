"""Tiny training batches for the RSSM's unit tests: random observations ``[4, L, 5]``, actions in [-1, 1], and a
reward that is a function of the observation, so that a model can learn it."""

from __future__ import annotations

import torch


def toy_batch(seed: int = 0, length: int = 10, action_dim: int = 1,
              reward_scale: float = 1.0) -> dict[str, torch.Tensor]:  # fmt: skip
    """``{"obs": [4, L, 5], "action": [4, L, action_dim], "reward": [4, L]}``: the same tensors for the same
    arguments."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(4, length, 5, generator=g)
    reward = obs[..., 0].sigmoid() * reward_scale  # × 1.0 is exact: the same bits as no scale
    return {"obs": obs, "action": torch.rand(4, length, action_dim, generator=g) * 2 - 1, "reward": reward}
