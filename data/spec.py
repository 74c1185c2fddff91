"""The task and observation spec that datasets and model checkpoints share.

``TaskSpec`` says what a dataset was recorded from and what a model was trained on: the task, its
action repeat, the observation kind and shape, the action shape and bounds. A dataset's
``meta.json`` is a ``DatasetMeta`` (the spec plus the format version); a checkpoint stores the spec.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

FORMAT_VERSION = 2
"""Dataset layout version: 2 added each episode's ``terminated`` flag (see ``data.store``); 1 still loads."""
OBS_KINDS = {"proprio": "obs", "pixels": "pixels"}


@dataclass(frozen=True)
class TaskSpec:
    """A task as the agent sees it: what every episode of a dataset and every model trained on it share."""

    task: str
    """Canonical ``domain-task`` name, e.g. ``cartpole-swingup``, or a Gymnasium name as given, ``gym:Hopper-v5``
    or ``gym:MODULE:ENV_ID``."""
    action_repeat: int
    """Env steps per decision; a decision's reward is summed over them."""
    obs_kind: str
    """``"proprio"`` (``obs`` float32 vectors) or ``"pixels"`` (``pixels`` uint8 HWC frames)."""
    obs_shape: tuple[int, ...]
    """Shape of one observation: ``(D,)`` or ``(H, W, 3)``."""
    action_shape: tuple[int, ...]
    """Shape of one action, ``(A,)`` for the suite."""
    action_low: tuple[float, ...]
    """Lower action bounds, flattened (one per action component)."""
    action_high: tuple[float, ...]
    """Upper action bounds, flattened."""

    def __post_init__(self) -> None:
        kind = type(self).__name__
        for name, cast in (("obs_shape", int), ("action_shape", int), ("action_low", float), ("action_high", float)):
            try:
                object.__setattr__(self, name, tuple(cast(v) for v in np.asarray(getattr(self, name)).ravel()))
            except (TypeError, ValueError):
                got = getattr(self, name)
                raise ValueError(f"{kind}.{name} must be a sequence of numbers, got {got!r}") from None
        if not isinstance(self.task, str) or not self.task:
            raise ValueError(f"{kind}.task must be a non-empty string, got {self.task!r}")
        v = self.action_repeat
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{kind}.action_repeat must be a positive integer, got {v!r}")
        if self.obs_kind not in OBS_KINDS:
            raise ValueError(f"{kind}.obs_kind must be one of {sorted(OBS_KINDS)}, got {self.obs_kind!r}")
        want = 1 if self.obs_kind == "proprio" else 3
        if len(self.obs_shape) != want or min(self.obs_shape) < 1 or (want == 3 and self.obs_shape[2] != 3):
            form = "(D,)" if want == 1 else "(H, W, 3)"
            raise ValueError(f"{kind}.obs_shape for {self.obs_kind} must be {form}, got {self.obs_shape}")
        if not self.action_shape or min(self.action_shape) < 1:
            raise ValueError(f"{kind}.action_shape must be non-empty and positive, got {self.action_shape}")
        n = int(np.prod(self.action_shape))
        low, high = np.asarray(self.action_low), np.asarray(self.action_high)
        if low.shape != (n,) or high.shape != (n,) or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"{kind}.action_low/high must be {n} finite numbers each, got {low}, {high}")
        if (low > high).any():
            raise ValueError(f"{kind}.action_low {low} exceeds action_high {high}")

    @property
    def obs_key(self) -> str:
        """The array name observations are stored under: ``obs`` or ``pixels``."""
        return OBS_KINDS[self.obs_kind]

    @property
    def obs_dtype(self) -> np.dtype:
        return np.dtype(np.float32 if self.obs_kind == "proprio" else np.uint8)

    @property
    def action_dim(self) -> int:
        return int(np.prod(self.action_shape))

    @property
    def spec(self) -> TaskSpec:
        """Just the task spec (a ``DatasetMeta`` without its format version)."""
        return TaskSpec(**{f.name: getattr(self, f.name) for f in fields(TaskSpec)})

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples as lists); ``json.dumps`` it to get text."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any] | str) -> Any:
        """From ``to_json()``'s dict or its JSON text; ValueError names a missing or unknown field."""
        if isinstance(obj, str):
            obj = json.loads(obj)
        if not isinstance(obj, Mapping):
            raise ValueError(f"expected a JSON object, got {type(obj).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(obj) - names)
        missing = sorted(n for n in names - set(obj) if n != "version")
        if unknown or missing:
            raise ValueError(f"missing fields {missing} / unknown fields {unknown}")
        return cls(**obj)

    @classmethod
    def from_env(cls, env: Any) -> Any:
        """The spec of episodes recorded from a ``data.envs.Env`` (or a ``data.gym_envs.GymEnv``)."""
        return cls(
            task=env.task,
            action_repeat=int(env.action_repeat),
            obs_kind=env.obs_kind,
            obs_shape=tuple(env.obs_shape),
            action_shape=tuple(env.action_shape),
            action_low=tuple(np.asarray(env.action_low, dtype=np.float32).ravel().tolist()),
            action_high=tuple(np.asarray(env.action_high, dtype=np.float32).ravel().tolist()),
        )

    def differences(self, other: TaskSpec) -> list[str]:
        """``field mine vs theirs`` for each field that differs."""
        return [
            f"{f.name} {getattr(self, f.name)!r} vs {getattr(other, f.name)!r}"
            for f in fields(self)
            if getattr(self, f.name) != getattr(other, f.name)
        ]


@dataclass(frozen=True)
class DatasetMeta(TaskSpec):
    """A dataset's ``meta.json``: the task spec every episode shares, and the layout's format version."""

    version: int = FORMAT_VERSION
    """Format version of the dataset layout."""

    def __post_init__(self) -> None:
        super().__post_init__()
        v = self.version
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"DatasetMeta.version must be a positive integer, got {v!r}")
        if v > FORMAT_VERSION:
            raise ValueError(f"dataset format version {v} is newer than this code's ({FORMAT_VERSION})")
