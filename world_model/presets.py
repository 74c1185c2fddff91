"""The project's one preset table: a name gives the planner's budget, the model's sizes and the training.

    PRESETS["cpu"].planner    planner.presets.PlannerPreset  (H, N, K, I, warm start)
    PRESETS["cpu"].model      world_model.learned.rssm.RSSMConfig
    PRESETS["cpu"].train      world_model.learned.training.TrainConfig

* ``planet`` — PlaNet's (Hafner et al. 2019): CEM over H=12 with N=1000, K=100, I=10 and no warm start
  (120k imagined transitions per decision); GRU 200, stochastic 30, hidden 200; batch 50 × length 50,
  Adam lr 1e-3, eps 1e-4, clip 1000, free nats 3 clamped per time step, plain KL, reward loss × 10.
* ``cpu`` — what two CPU cores afford: N=100, K=10, I=4 with warm start (4.8k
  transitions per decision); the same model; batch 16 × 32 (512 steps per update instead of 2500),
  free nats 1 clamped per time step (PlaNet's form) and DreamerV2's KL balancing α = 0.8. The KL
  settings matter most on proprio inputs; the per-step clamp beat the clamp on the mean in the KL
  ablation (BENCHMARKS.md; ``benchmarks/kl_ablation.py``).
* ``cpu-value`` (the online loop's default: ``train_agent``, ``api.online_loop``, the sweep's ``train-agent``
  job) — the best recipe measured on the six PlaNet tasks (attempt 4 of ``benchmarks/six-tasks/``): ``cpu`` with
  a value head V(s) at the end of a 4-decision horizon, regressed to the 0.7-expectile of its TD(λ) targets, and
  the free nats clamped on the batch's mean KL; its updates run fused (``TrainConfig.fused``: the same update in
  another rounding, 3-seed evidence in ``benchmarks/six-tasks/fused/``). ``train_model``'s offline fits keep
  ``cpu``.
* ``tiny`` — tests and smoke runs only: H=6, N=20, K=4, I=2; GRU 32, stochastic 8, hidden 32 (one layer),
  conv depth 4; batch 8 × length 20.

Scripts look presets up here by name (``PRESET_NAMES`` for their ``--preset`` choices).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from planner.presets import PlannerPreset
    from world_model.learned.rssm import RSSMConfig
    from world_model.learned.training import TrainConfig

#: The names, importable without torch (the scripts' ``--preset`` choices, checked before heavy imports).
PRESET_NAMES = ("planet", "cpu", "tiny", "cpu-value")
#: The online loop's preset when none is given (the best measured recipe; ``cpu`` and ``planet`` keep their meaning).
DEFAULT_PRESET = "cpu-value"


def loop_preset(given: str | None, saved: object = None) -> str:
    """The online loop's preset: ``given``, else a continued run's own ``saved`` one (runs from before
    ``DEFAULT_PRESET`` changed continue at theirs), else ``DEFAULT_PRESET``."""
    if given is not None:
        return given
    return saved if isinstance(saved, str) and saved in PRESET_NAMES else DEFAULT_PRESET


@dataclass(frozen=True)
class Preset:
    """Everything a preset name fixes."""

    planner: PlannerPreset
    """The planning budget in the optimizers' shared vocabulary."""
    model: RSSMConfig
    """The RSSM's sizes."""
    train: TrainConfig
    """Batch, optimizer and loss settings."""


def _table() -> dict[str, Preset]:
    from planner.presets import PlannerPreset
    from world_model.learned.rssm import RSSMConfig
    from world_model.learned.training import TrainConfig

    planet_model = RSSMConfig(deter=200, stoch=30, hidden=200, layers=2, embed=200, depth=32)
    cpu_planner = PlannerPreset(horizon=12, population=100, elites=10, iterations=4, warm_start=True)
    cpu_train = TrainConfig(batch=16, length=32, free_nats=1.0, free_nats_mode="step", kl_balance=0.8)
    table = {
        "planet": Preset(
            planner=PlannerPreset(horizon=12, population=1000, elites=100, iterations=10, warm_start=False),
            model=planet_model,
            train=TrainConfig(batch=50, length=50, free_nats_mode="step"),
        ),
        "cpu": Preset(planner=cpu_planner, model=planet_model, train=cpu_train),
        "tiny": Preset(
            planner=PlannerPreset(horizon=6, population=20, elites=4, iterations=2, warm_start=True),
            model=RSSMConfig(deter=32, stoch=8, hidden=32, layers=1, embed=32, depth=4),
            train=TrainConfig(batch=8, length=20),
        ),
        # Attempt 4's flags on cpu: --horizon 4 --value on --value-expectile 0.7 --free-nats-mode mean; --fused on.
        "cpu-value": Preset(
            planner=replace(cpu_planner, horizon=4),
            model=replace(planet_model, value=True),
            train=replace(cpu_train, free_nats_mode="mean", value_expectile=0.7, fused=True),
        ),
    }
    assert tuple(table) == PRESET_NAMES, f"PRESET_NAMES {PRESET_NAMES} must name the table's {tuple(table)}"
    return table


def __getattr__(name: str) -> Any:
    """``PRESETS``, built on first use (PEP 562) so that ``PRESET_NAMES`` imports without torch."""
    if name == "PRESETS":
        globals()["PRESETS"] = table = _table()
        return table
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
