"""data — dm-control and Gymnasium tasks by name, the episode store and the sequence sampler.

``make_env("cartpole-swingup")`` with PlaNet's per-task action repeat, proprio vectors or 64×64
pixels; ``make_env("gym:Hopper-v5")`` (or ``gym:MODULE:ENV_ID``) a Gymnasium env behind the same
interface (``data.gym_envs``, the optional ``gym`` extra); after each step an env's ``terminated``
(the task ended the episode) and ``truncated`` (the step cap) say why an episode ended. ``TaskSpec``,
the task and observation spec datasets and checkpoints share; one compressed ``.npz`` per finished
episode (with its ``terminated`` flag, format version 2) plus ``meta.json``; ``atomic``, the one
atomic file writer; a seeded sampler of fixed-length chunks ``[B, L, ...]``, short episodes padded
(``mask``, ``terminal``). Imports nothing of this project's.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what type checkers and IDEs see
    from .collect import episode_seeds, random_policy, run_episode
    from .envs import (
        ACTION_REPEAT,
        ALIASES,
        Env,
        RenderError,
        UnknownTaskError,
        default_action_repeat,
        make_env,
        resolve_task,
        task_names,
    )
    from .sampler import SequenceSampler
    from .spec import DatasetMeta, TaskSpec
    from .store import DatasetError, EpisodeStore, MetaMismatchError, load_episode

# Exports are loaded on first use (PEP 562), so `import data.envs` does not pull in torch
# (the sampler's) and scripts can check their arguments before the heavy imports.
_EXPORTS = {
    "episode_seeds": "collect",
    "random_policy": "collect",
    "run_episode": "collect",
    "ACTION_REPEAT": "envs",
    "ALIASES": "envs",
    "Env": "envs",
    "RenderError": "envs",
    "UnknownTaskError": "envs",
    "default_action_repeat": "envs",
    "make_env": "envs",
    "resolve_task": "envs",
    "task_names": "envs",
    "SequenceSampler": "sampler",
    "DatasetError": "store",
    "DatasetMeta": "spec",
    "TaskSpec": "spec",
    "EpisodeStore": "store",
    "MetaMismatchError": "store",
    "load_episode": "store",
}
__all__ = [
    "ACTION_REPEAT",
    "ALIASES",
    "DatasetError",
    "DatasetMeta",
    "TaskSpec",
    "Env",
    "EpisodeStore",
    "MetaMismatchError",
    "RenderError",
    "SequenceSampler",
    "UnknownTaskError",
    "default_action_repeat",
    "episode_seeds",
    "load_episode",
    "make_env",
    "random_policy",
    "resolve_task",
    "run_episode",
    "task_names",
]
assert set(__all__) == set(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
