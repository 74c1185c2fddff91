"""The policy-search race: every optimizer on 2-D terrains at an equal evaluation budget.

    python scripts/race.py [--terrain bowl|traps|rugged|all] [--seeds S] [--budget EVALS] [--out DIR]
    python scripts/race.py --lqr [--seeds S] [--budget EVALS] [--horizon H] [--out DIR]

Terrain mode runs every optimizer in ``planner.OPTIMIZERS`` on each terrain for S seeds. A run
repeats ask → evaluate → tell while the next batch fits in the budget: the batch that would
overrun it is not evaluated, so a run spends at most EVALS (less by under one batch; the count is
recorded). Per terrain it prints a Markdown table: the success rate (the final ``solution()``
lies within the terrain's success radius of the global optimum), how many runs' best-so-far
ever got there, the median evaluations until it first did (over those runs; "—" if none), and
the mean return of the final solution.

``--lqr`` instead plans an H-step action sequence for the LQR toy (``world_model.toy.worlds``) from
each seed's start state and reports the evaluations each optimizer's best-so-far needs to come
within 5% of the Riccati optimum's cost.

Options are scaled to the problems (OPTIONS_2D, OPTIONS_LQR in world_model.toy.race); everything goes to
OUT/results.json (refused if OUT already holds one).
"""

from __future__ import annotations

import sys
from pathlib import Path

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model import recording as _recording

# torch and the race's library (world_model.toy.race) are imported in main, so a mistyped flag is
# reported at once instead of after torch's import (seconds on a busy machine).


def main(argv: list[str] | None = None) -> int:
    parser = _cli.ArgumentParser(prog="race.py", description=__doc__.splitlines()[0])
    parser.add_argument("--terrain", default="all", help="one of world_model.toy.terrains' (bowl, traps, ...), or all "
                        "(default)")
    parser.add_argument("--seeds", type=_cli.positive_int, default=10, help="seeds per optimizer (default 10)")
    parser.add_argument("--budget", type=_cli.positive_int, default=None,
                        help="evaluations per run (default 2000 on terrains, 5000 with --lqr)")
    parser.add_argument("--lqr", action="store_true", help="measure evaluations to 5%% of the LQR optimum instead")
    parser.add_argument("--horizon", type=_cli.positive_int, default=10, help="LQR plan length H (default 10)")
    parser.add_argument("--optimizers", default="all", help="comma-separated registry names, or all (default)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for results.json and recording.rrd (default: print only)")
    _recording.add_rerun_args(parser)
    args = parser.parse_args(argv)
    _cli.check_out(args.out)
    import torch
    from tqdm import tqdm

    import planner
    from world_model.toy.race import lqr_race, lqr_table, race, terrain_table
    from world_model.toy.terrains import TERRAINS

    # Batches here are tiny: intra-op threads only add synchronization (a reduction over 5 numbers
    # took ~3 ms with 2 threads on the project's machines, 16 µs with one).
    torch.set_num_threads(1)

    if args.terrain != "all" and args.terrain not in TERRAINS:
        raise _cli.UsageError(f"--terrain {args.terrain!r} is not one of: {', '.join(TERRAINS)}, all")
    names = list(planner.OPTIMIZERS) if args.optimizers == "all" else args.optimizers.split(",")
    unknown = [n for n in names if n not in planner.OPTIMIZERS]
    if unknown:
        accepted = ", ".join(planner.OPTIMIZERS)
        raise _cli.UsageError(f"--optimizers: unknown {', '.join(unknown)}; choose from: {accepted}, all")
    out = _cli.prepare_out(args.out, markers=("results.json",)) if args.out is not None else None
    command = "python scripts/race.py " + " ".join(sys.argv[1:] if argv is None else argv)

    if args.lqr:
        budget = args.budget or 5000
        with tqdm(total=len(names) * args.seeds, desc="lqr", unit="run") as bar:
            result = lqr_race(names, args.seeds, budget, args.horizon, progress=bar)
        print(lqr_table(result, args.seeds))
        record = {"mode": "lqr", "command": command, "seeds": args.seeds, **result}
    else:
        budget = args.budget or 2000
        terrains = list(TERRAINS) if args.terrain == "all" else [args.terrain]
        results = []
        # Saving needs --out; without it only a spawned viewer records anything.
        mode = "off" if args.rerun == "save" and out is None else args.rerun
        rec = _recording.open_race_recording(mode, out, "race", every=args.rerun_every, top=args.rerun_top)
        with rec, tqdm(total=len(terrains) * len(names) * args.seeds, desc="race", unit="run") as bar:
            for name in terrains:
                terrain = TERRAINS[name]
                rec.log_terrain(name, terrain.image(128), float(terrain.low), float(terrain.high),
                                tuple(float(v) for v in terrain.optimum))
                results.append(race(terrain, names, args.seeds, budget, progress=bar,
                                    callback=rec.race_callback(seeds=min(args.seeds, 3))))
        print("\n\n".join(terrain_table(r, args.seeds) for r in results))
        record = {"mode": "terrains", "command": command, "seeds": args.seeds, "budget": budget, "terrains": results}
    if out is not None:
        _cli.atomic_write_json(out / "results.json", record)
    return 0

