"""Run a grid of tasks × optimizers × seeds of one job, here or on Ray, and summarize it.

    python scripts/sweep.py --job train-agent --task cartpole-swingup walker-walk --seed 0 1 2 --out runs/grid \\
        -- --env-steps 100000
    python scripts/sweep.py --job run-mpc --task cartpole-swingup --optimizer cem icem --seed 0 1 --workers 2 \\
        --out runs/mpc -- --model sim --preset cpu --episodes 5 --rerun off

Each run lands in OUT/TASK/OPTIMIZER/sSEED (see ``world_model.sweep``). The flags after ``--`` go to every
run unchanged, with ``{task}``, ``{optimizer}`` and ``{seed}`` filled in. ``--workers 1`` runs the grid in
this process without Ray; ``--workers N`` starts a local Ray instance of N CPUs; ``--address`` (or
``RAY_ADDRESS``) joins a running cluster, whose nodes must all see OUT and any path the runs read.
Running it again continues the grid: finished runs are skipped. Exit code 1 if any run failed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
from pathlib import Path

from world_model import cli  # noqa: F401  (first: sets MUJOCO_GL before mujoco is imported)
from world_model.cli import ArgumentParser, UsageError, nonnegative_int, positive_float, positive_int


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, passthrough = argv[:cut], argv[cut + 1:]
    from world_model.sweep import JOBS

    p = ArgumentParser(prog="sweep.py", description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog="the job's own flags follow --")
    p.add_argument("--job", required=True, choices=tuple(JOBS), help="what each run is")
    p.add_argument("--task", nargs="+", required=True, help="tasks, e.g. cartpole-swingup walker-walk")
    p.add_argument("--optimizer", nargs="+", default=None, help="optimizers (default: the job's own default)")
    p.add_argument("--seed", nargs="+", type=nonnegative_int, default=[0], help="seeds (default 0)")
    p.add_argument("--out", type=Path, required=True, help="the sweep's folder (runs, summary)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="1: in this process, no Ray (default); N > 1: a local Ray instance of N CPUs")
    p.add_argument("--address", default=os.environ.get("RAY_ADDRESS") or None,
                   help="join the Ray cluster at HOST:PORT (or auto) instead (default $RAY_ADDRESS)")
    p.add_argument("--connect-timeout", type=positive_float, default=30.0, help="seconds to reach --address (30)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (and CPUs) per run (default 1)")
    p.add_argument("--budgets", default=None, help="env-step budgets of the summary's curve table "
                   "(default: summarize's, plus --env-steps)")  # fmt: skip
    args = p.parse_args(argv)
    args.passthrough = passthrough
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)

    from world_model import sweep

    optimizers = args.optimizer or [sweep.DEFAULT_OPTIMIZER[args.job]]
    runs = sweep.expand_grid(args.job, args.task, optimizers, args.seed, args.passthrough, args.out, args.threads)
    keys = [r.key for r in runs]
    if len(set(keys)) != len(keys):
        raise UsageError(f"the grid names a run twice ({next(k for k in keys if keys.count(k) > 1)})")
    sweep.check_grid(runs)  # every run's flags, before anything starts
    budgets = _budgets(args)
    ray = None
    if args.address or args.workers > 1:  # before OUT is touched: an unreachable cluster starts nothing
        from world_model.dist import cluster

        ray = cluster.start(args.workers if not args.address else None, args.address, args.connect_timeout)
    try:
        return _run(args, runs, optimizers, budgets, ray)
    finally:
        if ray is not None:
            cluster.stop()


#: Seconds between refreshes of the running runs' progress on the sweep's bar.
REFRESH_S = 30.0


def _run(args: argparse.Namespace, runs: list, optimizers: list[str], budgets: list[int] | None, ray: object) -> int:
    from tqdm import tqdm

    from world_model import sweep

    sweep.prepare_sweep(args.out, args.job, args.passthrough)

    todo = [r for r in runs if sweep.state(r) != "complete"]
    counts = {"done": len(runs) - len(todo), "running": 0, "failed": 0}
    failures: list[tuple[sweep.Run, sweep.Outcome]] = []
    bar = tqdm(total=len(runs), initial=counts["done"], unit="run", desc=f"sweep {args.job}", dynamic_ncols=True)

    running: list[sweep.Run] = []
    lock = threading.Lock()

    def show() -> None:
        with lock:
            now = [p for p in map(sweep.progress, running) if p is not None]  # train-agent: steps, latest eval
            bar.set_postfix_str(f"done={counts['done']}, running={counts['running']}, failed={counts['failed']}, "
                                f"waiting={len(runs) - sum(counts.values())}" + "".join(f" | {p}" for p in now))

    def on_start(run: sweep.Run) -> None:
        counts["running"] += 1
        running.append(run)
        show()

    def on_done(run: sweep.Run, outcome: sweep.Outcome) -> None:
        counts["running"] -= 1
        running.remove(run)
        if outcome.status == "failed":
            counts["failed"] += 1
            failures.append((run, outcome))
            bar.write(f"FAILED {run.task} seed {run.seed} ({run.optimizer}): {outcome.error} (log: {outcome.log})",
                      file=sys.stderr)
        else:
            counts["done"] += 1
            how = " (resumed)" if outcome.resumed else " (restarted)" if outcome.moved_aside else ""
            ret = "-" if outcome.final_return is None else f"{outcome.final_return:.1f}"
            bar.write(f"{run.key}: return {ret}, {outcome.seconds:.0f} s{how}")
        bar.update(1)
        show()

    for run in runs:
        if run not in todo:
            bar.write(f"{run.key}: finished before, skipped (return {sweep.final_return(run)})")
    show()
    stop = threading.Event()

    def refresh() -> None:  # the running runs' progress, between their starts and ends
        while not stop.wait(REFRESH_S):
            show()

    threading.Thread(target=refresh, daemon=True).start()
    with bar, contextlib.ExitStack() as stack:
        stack.callback(stop.set)
        if ray is not None:
            from world_model.dist import sweep_tasks

            sweep_tasks.run_ray(ray, todo, on_start, on_done)
        else:
            sweep.run_local(todo, on_start, on_done)

    if args.job == "train-agent" and len(optimizers) > 1:
        # Curves are grouped by task, so each optimizer of a train-agent grid gets a summary of its own.
        groups = {o: ([r for r in runs if r.optimizer == o], args.out / sweep.SUMMARY / o) for o in optimizers}
    else:  # results.json tables are grouped by task and optimizer already
        groups = {"the grid": (runs, None)}
    for name, (mine, target) in groups.items():
        written = sweep.summarize(args.out, mine, budgets, target=target)
        if written is not None:
            print(f"summary of {name}: {written}")
    if failures:
        print(f"{len(failures)} of {len(runs)} runs failed; run the same command again to retry them", file=sys.stderr)
        return 1
    return 0


def _budgets(args: argparse.Namespace) -> list[int] | None:
    """The curve table's env-step budgets: --budgets, else summarize's defaults plus the runs' --env-steps."""
    if args.budgets is not None:
        from world_model.jobs.summarize import parse_budgets

        return parse_budgets(args.budgets)
    if args.job != "train-agent" or "--env-steps" not in args.passthrough:
        return None
    try:
        steps = int(args.passthrough[args.passthrough.index("--env-steps") + 1])
    except (IndexError, ValueError):
        return None  # the job's own parser says what is wrong
    return sorted({b for b in (25_000, 50_000, 100_000) if b < steps} | {steps})
