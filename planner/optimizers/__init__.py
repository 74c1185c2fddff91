"""Every optimizer, one registry: ``OPTIMIZERS[name]`` and ``make_optimizer(name, shape=..., ...)``.

All are batched ask/tell over candidates ``[N, *shape]`` (see ``base.Optimizer``); options share
one vocabulary (``population``, ``elites``, ``iterations``, ...) and each optimizer has defaults.
"""

from __future__ import annotations

from typing import Any

import torch

from planner.optimizers.base import Optimizer
from planner.optimizers.cem import CEM
from planner.optimizers.cmaes import CMAES
from planner.optimizers.es import RankES
from planner.optimizers.ga import GeneticAlgorithm
from planner.optimizers.hooke_jeeves import HookeJeeves
from planner.optimizers.icem import ICEM
from planner.optimizers.local import LocalSearch
from planner.optimizers.mppi import MPPI
from planner.optimizers.nelder_mead import NelderMead
from planner.optimizers.openai_es import OpenAIES
from planner.optimizers.random_shooting import RandomShooting

OPTIMIZERS: dict[str, type[Optimizer]] = {
    cls.name: cls
    for cls in (
        RandomShooting,
        CEM,
        ICEM,
        MPPI,
        GeneticAlgorithm,
        RankES,
        OpenAIES,
        CMAES,
        LocalSearch,
        HookeJeeves,
        NelderMead,
    )
}


def make_optimizer(
    name: str,
    shape: tuple[int, ...] | list[int],
    low: float | torch.Tensor = -1.0,
    high: float | torch.Tensor = 1.0,
    seed: int = 0,
    device: str | torch.device = "cpu",
    **options: Any,
) -> Optimizer:
    """Build the optimizer registered as ``name``; unknown names and unused options are refused."""
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {name!r}; choose from: {', '.join(OPTIMIZERS)}")
    return OPTIMIZERS[name](shape, low=low, high=high, seed=seed, device=device, **options)


__all__ = ["OPTIMIZERS", "Optimizer", "make_optimizer"]
