"""Table cells for the benchmark reports: mean ± standard error over seeds, and its Markdown text.

benchmarks/six-tasks/summarize_six.py and compare_attempts.py both use them (a hyphenated folder cannot be
imported, so the one copy lives here).
"""

from __future__ import annotations

from world_model.cli import mean_stderr


def mean_se(values: list[float]) -> tuple[float | None, float | None]:
    """Mean and standard error of ``values``: ``(None, None)`` for none, a None error for one."""
    return mean_stderr(values) if values else (None, None)


def fmt(m: float | None, se: float | None, digits: int = 1) -> str:
    """``"m ± se"`` with ``digits`` decimals, ``"m"`` without an error, ``"—"`` without a mean."""
    if m is None:
        return "—"
    return f"{m:.{digits}f} ± {se:.{digits}f}" if se is not None else f"{m:.{digits}f}"
