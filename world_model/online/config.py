"""What the online loop is told: its schedule (``LoopConfig``) and how it plans (``PlanConfig``), and how a trained
model plans afterwards (``PlanConfig.of_run``, ``PlanConfig.of_model``, from its checkpoint's ``extra``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any


@dataclass(frozen=True)
class LoopConfig:
    """The loop's schedule: S random seed episodes, then {C model updates; one planned episode} until N env steps."""

    env_steps: int
    """Total env steps to reach (N; env steps are decisions × action repeat)."""
    seed_episodes: int = 5
    """Random episodes before the first model (S)."""
    updates_per_episode: int = 100
    """Model updates before each planned episode (C)."""
    eval_every: int = 5000
    """Env steps between evaluation episodes (E; planned without noise, seeded apart), and one at the end."""
    noise: float = 0.3
    """Std of the Gaussian noise added to each planned action of a training episode."""
    seed: int = 0
    """Seeds the episodes, the planners, the model's initialization and the batches."""

    def __post_init__(self) -> None:
        for name in ("env_steps", "seed_episodes", "updates_per_episode", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"LoopConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"LoopConfig.noise must be a finite number >= 0, got {self.noise}")
        if self.seed < 0:
            raise ValueError(f"LoopConfig.seed must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class PlanConfig:
    """How each decision is planned: any registered optimizer over ``[N, H, A]`` action sequences."""

    optimizer: str = "cem"
    """A name of ``planner.OPTIMIZERS``."""
    horizon: int = 12
    """Decisions looked ahead (H)."""
    options: dict[str, Any] = field(default_factory=dict)
    """The optimizer's budget in the shared vocabulary (population, elites, iterations; what it takes)."""
    warm_start: bool = True
    """Start each decision's search from the previous plan shifted by one step."""
    bf16: bool = False
    """Imagine with the matmuls in bfloat16 (kernels.c's ``rssm_imagine_bf16``; a CPU with AVX512_BF16)."""

    @classmethod
    def from_preset(cls, preset: Any, optimizer: str = "cem", horizon: int | None = None,
                    **budget: int) -> PlanConfig:  # fmt: skip
        """The preset's budget (a ``planner.presets.PlannerPreset``) for ``optimizer``, with ``budget`` overrides.

        Raises:
            ValueError: an unknown optimizer, or a budget option it does not take.
        """
        from planner.presets import options_for

        return cls(optimizer, horizon or preset.horizon, options_for(optimizer, preset, budget), preset.warm_start)

    @classmethod
    def of_run(cls, extra: dict[str, Any], preset: Any, optimizer: str = "cem") -> PlanConfig:
        """The planner a loop ran with, exactly as its checkpoint's ``extra`` keeps it (to resume it); runs from
        before the optimizer, horizon and budget were kept planned with ``optimizer`` at ``preset``'s budget (a
        ``PlannerPreset``)."""
        from planner.presets import options_for

        optimizer = extra.get("optimizer", optimizer)
        return cls(optimizer, int(extra.get("horizon", preset.horizon)),
                   dict(extra.get("plan_options", options_for(optimizer, preset))), preset.warm_start,
                   bool(extra.get("plan_bf16", False)))  # fmt: skip

    @classmethod
    def of_model(cls, extra: dict[str, Any], preset: str | None = None, optimizer: str | None = None,
                 horizon: int | None = None, **budget: Any) -> tuple[PlanConfig, bool]:  # fmt: skip
        """How a trained model plans (its checkpoint's ``extra``), and whether with its loop's own budget: at
        ``preset`` (default the model's own, else ``cpu``) the preset's budget for ``optimizer`` (default the
        loop's), or, when both are the loop's, the loop's horizon and budget; ``horizon`` and ``budget``
        override either (run-mpc's flags).

        Raises:
            KeyError: an unknown preset. ValueError: an unknown optimizer, or a budget option it does not take.
        """
        from planner.presets import SHARED_OPTIONS
        from world_model.presets import PRESETS

        own = extra.get("preset") if extra.get("preset") in PRESETS else "cpu"
        preset, optimizer = preset or own, optimizer or extra.get("optimizer", "cem")
        budget_of = PRESETS[preset].planner
        from_run = extra.get("preset") == preset and extra.get("optimizer", "cem") == optimizer
        if from_run:
            kept = {k: int(v) for k, v in extra.get("plan_options", {}).items() if k in SHARED_OPTIONS}
            budget_of = replace(budget_of, horizon=int(extra.get("horizon", budget_of.horizon)), **kept)
        plan = cls.from_preset(budget_of, optimizer, horizon, **budget)
        return replace(plan, bf16=bool(extra.get("plan_bf16", False))), from_run
