"""A planning budget in the optimizers' shared vocabulary, and the options each optimizer takes from it.

A budget fills the shared option vocabulary; each optimizer takes only the options it uses
(``options_for``), so one budget serves every registered optimizer. The named budgets (PlaNet's, the
``cpu`` one these 2-core machines afford, ``tiny``) are part of ``world_model.presets``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from planner.optimizers import OPTIMIZERS


@dataclass(frozen=True)
class PlannerPreset:
    """A planning budget in the shared vocabulary."""

    horizon: int
    """Decisions looked ahead (H); candidates are ``[N, H, A]``."""
    population: int
    """Candidates per iteration (N)."""
    elites: int
    """Candidates refit to per iteration (K)."""
    iterations: int
    """Optimizer iterations per decision (I)."""
    warm_start: bool
    """Shift the last plan one step as the next decision's start (else start afresh, as PlaNet does)."""


#: The budget options every population-based optimizer shares (flags of the same names set them).
SHARED_OPTIONS = ("population", "elites", "iterations")


def options_for(optimizer: str, preset: PlannerPreset, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The options ``optimizer`` gets: the preset's values it uses, then ``overrides``.

    Overrides are what a user asked for explicitly; one the optimizer does not use is refused with
    ``ValueError`` (so a typed option is never silently ignored), while preset values it does not
    use are simply left out.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r}; choose from: {', '.join(OPTIMIZERS)}")
    accepted = OPTIMIZERS[optimizer].defaults
    overrides = dict(overrides or {})
    unused = sorted(k for k in overrides if k not in accepted)
    if unused:
        raise ValueError(
            f"optimizer {optimizer!r} does not use {', '.join('--' + k for k in unused)}; "
            f"it accepts: {', '.join(sorted(accepted)) or 'none'}"
        )
    options = {k: v for k, v in asdict(preset).items() if k in accepted and k in SHARED_OPTIONS}
    options.update(overrides)
    # A preset's elite count must still fit a smaller population the user chose.
    if "elites" in options and "elites" not in overrides and "population" in options:
        options["elites"] = max(1, min(options["elites"], options["population"] // 2 or 1))
    return options
