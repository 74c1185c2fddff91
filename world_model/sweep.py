"""Sweeps: a grid of tasks × optimizers × seeds expanded into runs of one job, each run in its own folder.

    OUT/sweep.json                     the grid (job, its flags) a later call must match to continue it
    OUT/TASK/OPTIMIZER/sSEED/          one run: the job's own files, plus
        log.txt                        everything the run printed (appended over attempts)
        attempt.json                   the latest attempt: host, pid, number, start and end, seconds, load average
        complete.json                  the job's mark that the run finished (world_model.cli.COMPLETE)
    OUT/_partial/TASK/OPTIMIZER/sSEED-N/  a run-mpc or policy-search attempt that did not finish, set aside
    OUT/summary/                       summarize's tables and plot over the finished runs

A run is the job's ``main(argv)`` called in process (here, or in a Ray task: ``world_model.dist``), so the
grid's runs are the same runs the scripts make. ``execute`` is idempotent: a finished run is skipped; an
unfinished train-agent run is continued with ``--resume`` (bit for bit); an unfinished run-mpc or
policy-search run is moved aside and started again. So a killed sweep, run again, finishes the grid.

This module never imports Ray: ``--workers 1`` runs the grid here, one run after another.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib
import json
import os
import socket
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from world_model import cli as _cli
from world_model.cli import COMPLETE, RunError, UsageError

#: Job name -> the module whose ``parse_args(argv)`` and ``main(argv)`` it is.
JOBS = {
    "train-agent": "world_model.jobs.train_agent",
    "run-mpc": "world_model.jobs.run_mpc",
    "policy-search": "world_model.jobs.policy_search",
}
#: Each job's optimizer when the sweep names none (the job's own default).
DEFAULT_OPTIMIZER = {"train-agent": "cem", "run-mpc": "cem", "policy-search": "cmaes"}
#: Flags the sweep sets for every run; passing them after ``--`` is refused.
SWEEP_FLAGS = ("--task", "--optimizer", "--seed", "--out", "--threads", "--resume")
#: train-agent keeps state to resume from; the others start again.
RESUMABLE = ("train-agent",)
SWEEP_FILE, LOG, ATTEMPT, PARTIAL, SUMMARY = "sweep.json", "log.txt", "attempt.json", "_partial", "summary"


@dataclass(frozen=True)
class Run:
    """One run of the grid: the job, its place in the grid, its folder and its arguments."""

    job: str
    task: str
    optimizer: str
    seed: int
    folder: str
    """Absolute path of the run's folder (a string, so the run pickles as plain data for Ray)."""
    argv: tuple[str, ...]
    """The job's arguments, ``--out`` included, ``--resume`` not (``execute`` adds it when resuming)."""
    threads: int = 1

    @property
    def key(self) -> str:
        return f"{self.task}/{self.optimizer}/s{self.seed}"


@dataclass(frozen=True)
class Outcome:
    """What became of a run: ``done``, ``skipped`` (finished before), or ``failed`` with the error's last line."""

    key: str
    status: str
    final_return: float | None = None
    error: str | None = None
    log: str | None = None
    seconds: float = 0.0
    resumed: bool = False
    moved_aside: str | None = None
    host: str | None = None

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def expand_grid(job: str, tasks: Sequence[str], optimizers: Sequence[str], seeds: Sequence[int],
                passthrough: Sequence[str], out: Path, threads: int = 1) -> list[Run]:  # fmt: skip
    """The runs of the grid, tasks outermost. ``{task}``, ``{optimizer}`` and ``{seed}`` in the passed-through
    flags are filled in per run (e.g. ``--model models/{task}/s{seed}``)."""
    if job not in JOBS:
        raise UsageError(f"--job {job!r} is not one of: {', '.join(JOBS)}")
    own = [a for a in passthrough if a.split("=", 1)[0] in SWEEP_FLAGS]
    if own:
        raise UsageError(f"{own[0].split('=', 1)[0]} is set by the sweep for every run; give it to sweep.py "
                         f"(before --), not to the job")  # fmt: skip
    out = Path(out).absolute()
    runs = []
    for task in tasks:
        for optimizer in optimizers:
            for seed in seeds:
                fill = {"task": task, "optimizer": optimizer, "seed": seed}
                try:
                    extra = [a.format(**fill) for a in passthrough]
                except (KeyError, IndexError, ValueError) as e:
                    raise UsageError(f"a flag after -- has a placeholder other than {{task}}, {{optimizer}}, "
                                     f"{{seed}}: {e}") from None  # fmt: skip
                folder = out / task / optimizer / f"s{seed}"
                argv = ("--task", task, "--optimizer", optimizer, "--seed", str(seed), "--threads", str(threads),
                        "--out", str(folder), *extra)  # fmt: skip
                runs.append(Run(job, task, optimizer, int(seed), str(folder), argv, threads))
    return runs


def check_grid(runs: Sequence[Run]) -> None:
    """Refuse, before anything starts, an unknown task or optimizer or a flag the job does not take."""
    import planner

    for task in dict.fromkeys(r.task for r in runs):
        _cli.check_task(task)
    unknown = [o for o in dict.fromkeys(r.optimizer for r in runs) if o not in planner.OPTIMIZERS]
    if unknown:
        raise UsageError(f"--optimizer {unknown[0]!r} is not one of: {', '.join(planner.OPTIMIZERS)}")
    for run in runs:
        module = importlib.import_module(JOBS[run.job])
        try:
            module.parse_args(list(run.argv))
        except UsageError as e:
            raise UsageError(f"{run.job} {run.key}: {e}") from None


def state(run: Run) -> str:
    """``complete`` (the job marked it), ``partial`` (its folder holds something else) or ``new``."""
    folder = Path(run.folder)
    if (folder / COMPLETE).is_file():
        return "complete"
    if folder.is_dir() and any(p.name not in (LOG, ATTEMPT) for p in folder.iterdir()):
        return "partial"
    return "new"


def final_return(run: Run) -> float | None:
    """The return the job recorded in its completion mark."""
    try:
        value = json.loads((Path(run.folder) / COMPLETE).read_text()).get("return")
    except (OSError, ValueError, AttributeError):
        return None
    return None if value is None else float(value)


def progress(run: Run) -> str | None:
    """A running train-agent run's latest row, ``TASK/sSEED 42k eval 213`` (steps reached, the latest loop
    evaluation so far), from its ``curve.csv``; None for other jobs or before the first row."""
    if run.job != "train-agent":
        return None
    from world_model.jobs.summarize import curve_points  # light; train_agent's read_curve would import torch

    try:
        with open(Path(run.folder) / "curve.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError):
        return None
    if not rows:
        return None
    evals = curve_points(rows)
    shown = f"{evals[-1][1]:.0f}" if evals else "-"
    return f"{run.task}/s{run.seed} {int(rows[-1]['env_steps']) // 1000}k eval {shown}"


def set_aside(run: Run) -> Path:
    """Move an unfinished run's folder to ``OUT/_partial/TASK/OPTIMIZER/sSEED-N`` (N the first free number)."""
    folder = Path(run.folder)
    out = folder.parents[2]
    base = out / PARTIAL / run.task / run.optimizer
    base.mkdir(parents=True, exist_ok=True)
    n = 1
    while (base / f"s{run.seed}-{n}").exists():
        n += 1
    target = base / f"s{run.seed}-{n}"
    os.replace(folder, target)
    return target


def execute(run: Run, attempt_label: str = "local") -> Outcome:
    """Run ``run`` to its end in this process (skip it if finished, resume or restart it if not).

    Everything the job prints goes to the run's log.txt; any error becomes a ``failed`` outcome carrying
    its last line (the traceback is in the log). ``attempt_label`` names where it runs (attempt.json).
    """
    start = time.perf_counter()
    folder = Path(run.folder)
    host = socket.gethostname()
    status = state(run)
    if status == "complete":
        return Outcome(run.key, "skipped", final_return(run), log=str(folder / LOG), host=host)
    argv, resumed, aside = list(run.argv), False, None
    attempts = 1
    with contextlib.suppress(OSError, ValueError, AttributeError):
        attempts = int(json.loads((folder / ATTEMPT).read_text()).get("attempt", 0)) + 1
    if status == "partial":
        if run.job in RESUMABLE:
            argv.append("--resume")
            resumed = True
        else:
            aside = str(set_aside(run))
    folder.mkdir(parents=True, exist_ok=True)
    record = {"key": run.key, "host": host, "pid": os.getpid(), "attempt": attempts, "where": attempt_label,
              "resumed": resumed, "moved_aside": aside, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "load_at_start": os.getloadavg()}  # fmt: skip
    _cli.atomic_write_json(folder / ATTEMPT, record)
    module = importlib.import_module(JOBS[run.job])
    error = None
    with open(folder / LOG, "a", buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"--- sweep: {run.job} {' '.join(argv)} (attempt {attempts}, {attempt_label}, pid {os.getpid()})")
        try:
            code = module.main(argv)
            if code:
                error = f"exit code {code}"
        except (UsageError, RunError) as e:
            error = _cli.one_line(e)
            print(f"error: {error}")
        except Exception as e:  # a bug in one run must not stop the grid; its traceback is in the log
            traceback.print_exc()
            error = _cli.one_line(f"{type(e).__name__}: {e}")
    seconds = time.perf_counter() - start
    with contextlib.suppress(OSError):  # the machine's load beside the run's time (BENCHMARKS.md asks for both)
        record.update(seconds=round(seconds, 1), load_at_end=os.getloadavg(),
                      ended=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        _cli.atomic_write_json(folder / ATTEMPT, record)
    if error is None and state(run) != "complete":
        error = f"{run.job} returned without marking the run complete ({COMPLETE})"
    if error is not None:
        return Outcome(run.key, "failed", error=error, log=str(folder / LOG), seconds=seconds, resumed=resumed,
                       moved_aside=aside, host=host)  # fmt: skip
    return Outcome(run.key, "done", final_return(run), log=str(folder / LOG), seconds=seconds, resumed=resumed,
                   moved_aside=aside, host=host)  # fmt: skip


def prepare_sweep(out: Path, job: str, passthrough: Sequence[str]) -> None:
    """Create OUT and record the grid's job and flags; an OUT holding another sweep's is refused."""
    out = Path(out)
    _cli.check_out(out)
    record = {"job": job, "flags": list(passthrough)}
    path = out / SWEEP_FILE
    if path.exists():
        try:
            held = json.loads(path.read_text())
            same = {"job": held.get("job"), "flags": held.get("flags")} == record
        except (OSError, ValueError, AttributeError):
            same = False
        if not same:
            raise UsageError(f"--out {out} holds a sweep of other settings ({path}); continue it with the same "
                             f"--job and flags, or choose a new folder")  # fmt: skip
        return
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"--out {out} is not empty and holds no sweep; choose a new folder")
    _cli.prepare_out(out)
    _cli.atomic_write_json(path, record)


def run_local(runs: Sequence[Run], on_start: Callable[[Run], None],
              on_done: Callable[[Run, Outcome], None]) -> list[Outcome]:  # fmt: skip
    """The grid in this process, one run after another (``--workers 1``)."""
    outcomes = []
    for run in runs:
        on_start(run)
        outcome = execute(run)
        on_done(run, outcome)
        outcomes.append(outcome)
    return outcomes


def summarize(out: Path, runs: Iterable[Run], budgets: Sequence[int] | None = None,
              target: Path | None = None) -> Path | None:
    """summarize.py over the finished runs, written to ``target`` (default OUT/summary/; None if no run finished)."""
    from world_model.jobs import summarize as job

    folders = [r.folder for r in runs if state(r) == "complete"]
    if not folders:
        return None
    target = Path(target) if target is not None else Path(out) / SUMMARY
    argv = [*folders, "--out", str(target)]
    if budgets:
        argv += ["--budgets", ",".join(str(b) for b in sorted(set(budgets)))]
    job.main(argv)  # prints the tables, writes summary.md / .json / .png
    return target
