"""Train an RSSM on a fixed episode store: the train-model job's loop as a library call.

    state = FitState.new(store, model_config, train_config, FitConfig(steps=5000), device)
    result = fit(store, out, state, FitConfig(steps=5000), preset="cpu")

The last ``val_fraction`` of the episodes (at least one) are held out. Every ``eval_every`` steps (and at the
last) one JSON line goes to ``out/metrics.jsonl``: the step, the training losses and the validation errors
(``training.evaluate``); every ``checkpoint_every`` steps (and at the last) ``out/latest.pt``. Batch i depends
only on (seed, i), and the checkpoint holds the generator and Adam, so a run resumed from its checkpoint
(``FitState.resumed``) ends exactly where an uninterrupted one would.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data import atomic
from data.sampler import SequenceSampler
from data.store import EpisodeStore
from world_model.learned.checkpoint import capture_rng, save_checkpoint
from world_model.learned.rssm import RSSMConfig
from world_model.learned.training import BlockSeededBatches, TrainConfig, TrainResult, evaluate, train
from world_model.learned.training_run import TrainingRun, new_run, resume_run

METRICS = "metrics.jsonl"
CHECKPOINT = "latest.pt"
RUN_KEYS = ("preset", "seed", "device", "block", "reward_const", "train_episodes", "val_episodes", "val_batches",
            "skipped")  # fmt: skip
"""What a fit's checkpoint carries in ``extra`` to be resumed (the online loop's checkpoints lack most)."""


@dataclass(frozen=True)
class FitConfig:
    """How long to train and how often to validate and save."""

    steps: int
    """Total updates to reach."""
    eval_every: int = 500
    """Updates between validations (one line of ``metrics.jsonl`` each)."""
    checkpoint_every: int = 1000
    """Updates between checkpoints; also the block of the batch seeding (kept with the run)."""
    val_fraction: float = 0.1
    """Share of the episodes held out for validation: the last ones, at least one, never all."""
    val_batches: int = 4
    """Fixed validation batches, drawn once."""
    seed: int = 0
    """Seeds the model's initialization and the batches."""


@dataclass
class FitState:
    """What a fit starts from: a new model, or the run a checkpoint holds."""

    run: TrainingRun
    train_episodes: list[int]
    val_episodes: list[int]
    reward_const: float
    """The mean training reward: validation's constant baseline."""
    block: int
    """Batches per seeding block (a new run's ``checkpoint_every``)."""
    val_batches: int
    skipped: int
    """Batches skipped for non-finite losses so far."""
    seed: int

    @property
    def step(self) -> int:
        return self.run.step

    @classmethod
    def new(cls, store: EpisodeStore, model_config: RSSMConfig, train_config: TrainConfig, schedule: FitConfig,
            device: torch.device | str = "cpu") -> FitState:  # fmt: skip
        """A fresh RSSM, its normalization and the reward baseline from the training episodes."""
        train_idx, val_idx = split(store.indices(), schedule.val_fraction)
        episodes = [store.load(i) for i in train_idx]
        reward_const = float(np.concatenate([ep["reward"] for ep in episodes]).mean())
        spec = store.meta.spec
        observations = [ep["obs"] for ep in episodes] if spec.obs_kind == "proprio" else []
        run = new_run(model_config, train_config, spec, schedule.seed, torch.device(device), observations)
        return cls(run, train_idx, val_idx, reward_const, schedule.checkpoint_every, schedule.val_batches, 0,
                   schedule.seed)  # fmt: skip

    @classmethod
    def resumed(cls, payload: dict[str, Any], ckpt: Path, device: torch.device | str = "cpu",
                overrides: Callable[[TrainConfig], TrainConfig] | None = None) -> FitState:  # fmt: skip
        """The run in checkpoint ``payload`` (read from ``ckpt``, its ``extra`` holding ``RUN_KEYS``)."""
        extra = payload["extra"]
        run = resume_run(payload, ckpt, torch.device(device), overrides)
        return cls(run, list(extra["train_episodes"]), list(extra["val_episodes"]), float(extra["reward_const"]),
                   int(extra["block"]), int(extra["val_batches"]), int(extra["skipped"]), int(extra["seed"]))


def split(indices: list[int], val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, validation) episode indices: the last ``val_fraction`` (at least one, never all) held out."""
    n_val = min(max(1, round(val_fraction * len(indices))), len(indices) - 1)
    return indices[:-n_val], indices[-n_val:]


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl``; a line cut by a crash ends the usable log."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records


def truncate_metrics(path: Path, step: int) -> None:
    """Keep only the records up to ``step`` (those a resumed run will not write again)."""
    kept = [r for r in read_metrics(path) if int(r.get("step", 0)) <= step]
    atomic.write_text(path, "".join(json.dumps(r) + "\n" for r in kept))


def append_metrics(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def fit(store: EpisodeStore, out: Path, state: FitState, schedule: FitConfig, *, preset: str,
        device: torch.device | str = "cpu", data: str | None = None, should_stop: Callable[[], bool] | None = None,
        on_metrics: Callable[[int, dict[str, Any]], None] | None = None,
        on_step: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:  # fmt: skip
    """Train ``state``'s model on ``store`` to ``schedule.steps`` updates, writing ``out/metrics.jsonl`` and
    ``out/latest.pt``; a stop (``should_stop``) saves the step it stopped at. ``on_metrics(step, record)`` follows
    each metrics line, ``on_step(step, loss parts)`` each update. ``data`` names the store in the checkpoint (as the
    user gave its path; default the store's folder).

    Raises:
        ValueError: sequences no longer than the open-loop horizon, or too long for the episodes.
        training.NonFiniteLossError: a non-finite step under ``on_nonfinite="stop"`` (the last checkpoint stays).
    """
    out, run, config = Path(out), state.run, state.run.config
    ckpt, spec = out / CHECKPOINT, store.meta.spec
    H = config.openloop_horizon
    if config.length <= H:
        raise ValueError(f"sequences of {config.length} steps must be longer than the {H} open-loop validation "
                         f"steps; give a length of at least {H + 1}")  # fmt: skip
    truncate_metrics(out / METRICS, run.step)
    sampler = SequenceSampler(store, config.batch, config.length, seed=state.seed, episodes=state.train_episodes)
    val_sampler = SequenceSampler(store, config.batch, config.length, seed=state.seed + 1,
                                  episodes=state.val_episodes)  # fmt: skip
    val_batches = [val_sampler.sample() for _ in range(state.val_batches)]
    batches = BlockSeededBatches(sampler, state.seed, state.block, start=run.step)
    extra = {
        "preset": preset, "seed": state.seed, "device": str(torch.device(device).type), "block": state.block,
        "reward_const": state.reward_const, "train_episodes": list(state.train_episodes),
        "val_episodes": list(state.val_episodes), "val_batches": state.val_batches,
        "data": data if data is not None else str(store.root),
    }  # fmt: skip
    saved = {"step": run.step if ckpt.exists() else None}

    def save(step: int, skipped: int) -> None:
        save_checkpoint(ckpt, run.model, run.model_config, spec, step=step, train_config=config,
                        optimizer=run.optimizer, rng=capture_rng({"train": run.generator}),
                        extra={**extra, "skipped": skipped})  # fmt: skip
        saved["step"] = step

    def metrics(step: int, record: dict[str, Any]) -> None:
        append_metrics(out / METRICS, record)
        if on_metrics is not None:
            on_metrics(step, record)

    result = train(run.model, run.optimizer, batches, config, steps=schedule.steps, start_step=run.step,
                   generator=run.generator, eval_every=schedule.eval_every,
                   evaluate_fn=lambda: evaluate(run.model, val_batches, state.reward_const, config),
                   checkpoint_every=schedule.checkpoint_every, save=save, on_metrics=metrics, on_step=on_step,
                   should_stop=should_stop, skipped=state.skipped)  # fmt: skip
    if result.stopped and saved["step"] != result.step:
        save(result.step, result.skipped)
    run.step, state.skipped = result.step, result.skipped
    return result
