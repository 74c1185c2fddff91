"""The state a training job starts from: a new model, or a run resumed from its checkpoint.

train-model (``learned.fit``) and the online loop (``world_model.online``) both begin by either building a fresh RSSM
(global RNGs seeded, proprio normalization from the given observations, Adam, the batch generator
seeded) or restoring one from ``latest.pt`` (weights, Adam's state, the generator's state, the step);
``new_run`` and ``resume_run`` are that one routine, so a resumed run continues bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data.spec import TaskSpec
from world_model.cli import seed_globals
from world_model.learned.adam import Adam
from world_model.learned.checkpoint import build_model, restore_rng
from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig, make_adam, observation_stats, train_config_from_dict


@dataclass
class TrainingRun:
    """What training continues from."""

    model: RSSM
    model_config: RSSMConfig
    config: TrainConfig
    optimizer: Adam
    generator: torch.Generator
    """The batch generator (its state is checkpointed as ``train``)."""
    step: int
    """Updates done."""
    extra: dict[str, Any]
    """The checkpoint's ``extra`` (empty for a new run)."""


def ends_episodes(spec: TaskSpec) -> bool:
    """Whether a task's episodes may end before their step cap: Gymnasium's may (Hopper falls), dm-control's
    suite tasks never do, so their models keep no continuation head and train as they always have."""
    return spec.task.startswith("gym:")


def new_run(model_config: RSSMConfig, config: TrainConfig, spec: TaskSpec, seed: int, device: torch.device,
            observations: Sequence[np.ndarray] = ()) -> TrainingRun:  # fmt: skip
    """A fresh RSSM for ``spec``: globals seeded by ``seed``, proprio normalization from ``observations``
    (each ``[T_i, D]``), Adam, and the batch generator seeded by ``seed``; a continuation head where the task's
    episodes can end (``ends_episodes``)."""
    seed_globals(seed)
    if ends_episodes(spec) and not model_config.continuation:
        model_config = replace(model_config, continuation=True)
    model = RSSM.from_config(model_config, spec.obs_kind, spec.obs_shape, spec.action_dim)
    if spec.obs_kind == "proprio":
        mean, std = observation_stats(list(observations))
        model.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    model.to(device)
    optimizer = make_adam(model, config)
    generator = torch.Generator(device=device)
    generator.manual_seed(seed)
    return TrainingRun(model, model_config, config, optimizer, generator, 0, {})


def resume_run(payload: dict[str, Any], ckpt: Path, device: torch.device, overrides: Any = None) -> TrainingRun:
    """The run in checkpoint ``payload`` (read from ``ckpt``; the caller has checked its spec against the
    data with ``checkpoint.check_spec``, mapping a mismatch to its own error). ``overrides(saved
    TrainConfig) -> TrainConfig`` checks the flags given on resume against the run's
    (``cli.train_config_from_args``)."""
    model, model_config, _ = build_model(payload, ckpt)
    config = train_config_from_dict(payload["train_config"])
    if overrides is not None:
        config = overrides(config)
    model.to(device)
    optimizer = make_adam(model, config)
    optimizer.load_state_dict(payload["optimizer"])
    generator = torch.Generator(device=device)
    restore_rng(payload["rng"], {"train": generator})
    return TrainingRun(model, model_config, config, optimizer, generator, int(payload["step"]),
                       dict(payload.get("extra") or {}))  # fmt: skip
