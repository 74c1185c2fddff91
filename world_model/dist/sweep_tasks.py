"""A sweep's runs as Ray tasks: each calls ``world_model.sweep.execute`` in the worker, with its own threads."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from world_model import sweep as _sweep

#: A run whose worker process dies (SIGKILL, a lost node) is started again this many times; being
#: idempotent, the retry resumes (train-agent) or restarts (the others) the run in its folder.
MAX_RETRIES = 3


def _execute(run: _sweep.Run) -> _sweep.Outcome:
    import os

    import world_model.cli  # noqa: F401  (first: sets MUJOCO_GL before mujoco is imported)

    os.environ["OMP_NUM_THREADS"] = str(run.threads)
    return _sweep.execute(run, attempt_label="ray")


def run_ray(ray: object, runs: Sequence[_sweep.Run], on_start: Callable[[_sweep.Run], None],
            on_done: Callable[[_sweep.Run, _sweep.Outcome], None], poll: float = 1.0) -> list[_sweep.Outcome]:  # fmt: skip
    """Submit every run (Ray starts as many at once as the CPUs allow, ``threads`` each); report each as it
    starts (its attempt.json appears) and ends."""
    remote = ray.remote(max_retries=MAX_RETRIES, retry_exceptions=False)(_execute)  # type: ignore[attr-defined]
    started_after = time.time()
    pending = {remote.options(num_cpus=run.threads, name=f"sweep {run.key}").remote(run): run for run in runs}
    seen: set[str] = set()
    outcomes: dict[str, _sweep.Outcome] = {}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1, timeout=poll)  # type: ignore[attr-defined]
        for run in pending.values():
            attempt = Path(run.folder) / _sweep.ATTEMPT
            if run.key not in seen and attempt.exists() and attempt.stat().st_mtime >= started_after - 1:
                seen.add(run.key)
                on_start(run)
        for ref in done:
            run = pending.pop(ref)
            try:
                outcome = ray.get(ref)  # type: ignore[attr-defined]
            except Exception as e:  # retries exhausted (the worker kept dying), or Ray itself failed
                outcome = _sweep.Outcome(run.key, "failed", error=f"{type(e).__name__}: {str(e).splitlines()[0]}",
                                         log=str(Path(run.folder) / _sweep.LOG))  # fmt: skip
            if run.key not in seen:
                seen.add(run.key)
                on_start(run)
            on_done(run, outcome)
            outcomes[run.key] = outcome
    return [outcomes[r.key] for r in runs]
