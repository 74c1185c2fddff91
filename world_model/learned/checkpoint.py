"""RSSM checkpoints: ``OUT/latest.pt`` written atomically, loaded with checks on task and observations.

A checkpoint is one ``torch.save``d dict of plain data (tensors, numbers, strings, lists), so it
loads with ``weights_only=True``::

    format        "latent-mpc/rssm/1"
    step          updates done
    model         the RSSM's state dict (includes the proprio normalization buffers obs_mean/obs_std)
    model_config  RSSMConfig as a dict
    train_config  TrainConfig as a dict
    spec          TaskSpec as a dict: task, action repeat, observation and action spec
    normalization {"mean": [...], "std": [...]} (a readable copy of the buffers; None for pixels)
    optimizer     Adam's state dict (training only)
    rng           torch / numpy / python global states and named torch.Generator states
    extra         anything the trainer needs to resume (seed, data block, split, counters)
"""

from __future__ import annotations

import io
import os
import random
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data import atomic
from data.spec import TaskSpec
from world_model.learned.adam import Adam
from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig

FORMAT = "latent-mpc/rssm/1"
CHECKPOINT_NAME = "latest.pt"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit what it is loaded for; the message names the file."""


def checkpoint_path(path: str | os.PathLike[str]) -> Path:
    """``OUT`` or ``OUT/latest.pt`` -> the checkpoint file."""
    path = Path(path)
    return path / CHECKPOINT_NAME if path.is_dir() else path


def capture_rng(generators: dict[str, torch.Generator] | None = None) -> dict[str, Any]:
    """Global torch/numpy/python RNG states and the states of named generators, as plain data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached": float(cached), "kind": str(kind)},
        "python": random.getstate(),
        "generators": {name: g.get_state() for name, g in (generators or {}).items()},
    }  # fmt: skip


def restore_rng(state: dict[str, Any], generators: dict[str, torch.Generator] | None = None) -> None:
    """Undo ``capture_rng``: set the global states and the named generators' states."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    for name, g in (generators or {}).items():
        g.set_state(state["generators"][name])


def save_checkpoint(
    path: str | os.PathLike[str],
    model: RSSM,
    model_config: RSSMConfig,
    spec: TaskSpec,
    *,
    step: int = 0,
    train_config: TrainConfig | None = None,
    optimizer: Adam | None = None,
    rng: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically to ``path`` (a file, or a folder to hold ``latest.pt``); returns the file."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    normalization = None
    if model.obs_kind == "proprio":
        normalization = {"mean": model.obs_mean.tolist(), "std": model.obs_std.tolist()}
    payload = {
        "format": FORMAT,
        "step": int(step),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "model_config": asdict(model_config),
        "train_config": asdict(train_config) if train_config is not None else None,
        "spec": spec.spec.to_json(),
        "normalization": normalization,
        "optimizer": _to_cpu(optimizer.state_dict()) if optimizer is not None else None,
        "rng": rng,
        "extra": extra or {},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic.write_bytes(path, buf.getvalue())
    return path


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_cpu(v) for v in obj]
    return obj


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint's dict; CheckpointError naming the file if it is missing, truncated or not ours."""
    file = checkpoint_path(path)
    if not file.is_file():
        raise CheckpointError(f"{file}: no checkpoint there")
    try:
        payload = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, bad pickle, wrong file type: torch raises many kinds
        raise CheckpointError(f"{file}: unreadable or corrupt checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{file}: not an RSSM checkpoint (format {got!r}, expected {FORMAT!r})")
    return payload


#: What a weights-only copy keeps from ``extra`` (the run's identity and the budget it planned with, not its
#: resume state).
_EXTRA_KEPT = ("preset", "seed", "optimizer", "horizon", "plan_options", "plan_bf16")


def export_weights(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """Copy the checkpoint in ``src`` to ``dst/latest.pt`` without what only training needs (Adam's state,
    RNG states, resume counters): a model to plan with, loadable by every ``--model DIR``, a third the size."""
    payload = read_checkpoint(src)
    build_model(payload, checkpoint_path(src))  # refuse to copy what would not load
    slim = {**payload, "optimizer": None, "rng": None,
            "extra": {**{k: v for k, v in payload.get("extra", {}).items() if k in _EXTRA_KEPT},
                      "exported_from_step": int(payload.get("step", 0))}}  # fmt: skip
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(slim, buf)
    return atomic.write_bytes(dst / CHECKPOINT_NAME, buf.getvalue())


def spec_of(payload: dict[str, Any], file: Path | str = "checkpoint") -> TaskSpec:
    """The checkpoint's TaskSpec; CheckpointError if it has none or a malformed one."""
    try:
        return TaskSpec(**payload["spec"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{file}: checkpoint has no valid spec ({type(e).__name__}: {e})") from None


def build_model(payload: dict[str, Any], file: Path | str = "checkpoint") -> tuple[RSSM, RSSMConfig, TaskSpec]:
    """A model with the checkpoint's weights (on the CPU), its config and spec."""
    try:
        config = RSSMConfig(**payload["model_config"])
        spec = spec_of(payload, file)
        model = RSSM.from_config(config, spec.obs_kind, spec.obs_shape, spec.action_dim)
        model.load_state_dict(payload["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{file}: checkpoint does not describe a valid RSSM ({type(e).__name__}: {e})") from None
    return model, config, spec


def check_spec(spec: TaskSpec, file: Path | str, expect_task: str | None, expect_obs_shape: Any) -> None:
    """CheckpointError naming both sides if ``spec`` is not for ``expect_task`` / ``expect_obs_shape``."""
    if expect_task is not None and spec.task != expect_task:
        raise CheckpointError(f"{file}: model was trained on task {spec.task!r}, but {expect_task!r} was asked for")
    if expect_obs_shape is not None and tuple(int(s) for s in expect_obs_shape) != spec.obs_shape:
        raise CheckpointError(
            f"{file}: model expects {spec.obs_kind} observations of shape {list(spec.obs_shape)}, "
            f"but the observations are {list(expect_obs_shape)}"
        )


def load_run(
    path: str | os.PathLike[str],
    expect_task: str | None = None,
    expect_obs_shape: tuple[int, ...] | None = None,
    device: str | torch.device = "cpu",
) -> tuple[RSSM, TaskSpec, dict[str, Any]]:
    """``load_model``'s model and spec, and the checkpoint's ``extra`` (the run's preset, seed and planning
    budget), from one read of the file."""
    file = checkpoint_path(path)
    payload = read_checkpoint(file)
    spec = spec_of(payload, file)
    check_spec(spec, file, expect_task, expect_obs_shape)
    model, _, spec = build_model(payload, file)
    return model.to(device).eval(), spec, dict(payload.get("extra") or {})


def load_model(
    path: str | os.PathLike[str],
    expect_task: str | None = None,
    expect_obs_shape: tuple[int, ...] | None = None,
    device: str | torch.device = "cpu",
) -> tuple[RSSM, TaskSpec]:
    """Load ``OUT`` (its ``latest.pt``) or a checkpoint file as an eval-mode model on ``device`` and its spec.

    Raises:
        CheckpointError: missing/corrupt file, or a task / observation shape other than expected.
    """
    model, spec, _ = load_run(path, expect_task, expect_obs_shape, device)
    return model, spec
