"""Issue 37's workload, paired: train_model at a base revision and at this checkout, interleaved, whole processes.

    python benchmarks/update_ab.py --base f617124 --data DATA --json benchmarks/update-cost/ab-f617124.json

DATA: 6 random cheetah-run episodes (``collect_data.py --task cheetah-run --episodes 6 --out DATA``). Each round
runs ``train_model.py --data DATA --steps 400 --preset cpu --threads 1 --rerun off`` once with the base revision's
code (unpacked by ``git archive``, its packages first on PYTHONPATH) and once with this checkout's, in ABBA order,
and takes each process's CPU time (user + system, from ``wait4``; robust to other jobs on a shared machine) and
wall time. The medians of the per-round ratios base / head are the speed-ups; the final validation reward error
(``val_reward_mse`` of the last ``metrics.jsonl`` line) of both is kept, as the issue bounds it at 1.25× the base's.
``--head-flags "--fused on"`` adds train_model flags to this checkout's side only (a flag the base may not have).
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from data import atomic
from world_model import cli as _cli

ROOT = Path(__file__).resolve().parents[1]


def run(tree: Path, data: Path, out: Path, steps: int, env: dict[str, str], flags: list[str]) -> dict[str, Any]:
    """One train_model process from ``tree``: its CPU and wall seconds and final validation reward error."""
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(tree / "scripts" / "train_model.py"), "--data", str(data), "--out",
                             str(out), "--steps", str(steps), "--preset", "cpu", "--threads", "1", "--rerun", "off",
                             "--eval-every", str(steps), "--checkpoint-every", str(steps), *flags],
                            cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise _cli.RunError(f"train_model in {tree} failed: {_cli.one_line(err[-600:])}")
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    shutil.rmtree(out)
    return {"cpu_s": usage.ru_utime + usage.ru_stime, "wall_s": wall, "val_reward_mse": last["val_reward_mse"],
            "val_reward_mse_openloop": last["val_reward_mse_openloop"]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = _cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="the revision to compare against (e.g. f617124)")
    p.add_argument("--data", type=Path, required=True, help="the dataset (6 random cheetah-run episodes)")
    p.add_argument("--json", type=Path, required=True, help="where the results go (written atomically)")
    p.add_argument("--steps", type=_cli.positive_int, default=400, help="updates per process (default 400)")
    p.add_argument("--rounds", type=_cli.positive_int, default=4, help="paired rounds (default 4)")
    p.add_argument("--head-flags", default="", help='train_model flags for this checkout\'s side (e.g. "--fused on")')
    args = p.parse_args(argv)
    if not (args.data / "meta.json").is_file():
        raise _cli.UsageError(f"--data {args.data}: not a dataset folder (no meta.json)")
    _cli.check_out(args.json.parent, "--json", args.json)
    have = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", f"{args.base}^{{commit}}"],
                          capture_output=True, text=True)  # fmt: skip
    if have.returncode != 0:
        raise _cli.UsageError(f"--base {args.base}: not a revision of {ROOT}")
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()  # fmt: skip
    from world_model.learned import ckernels

    with tempfile.TemporaryDirectory(prefix="update-ab-") as tmp:
        base = Path(tmp) / "base"
        base.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.base], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive.stdout, check=True)
        envs = {"base": {**os.environ, "PYTHONPATH": str(base)}, "head": dict(os.environ)}
        trees = {"base": base, "head": ROOT}
        flags = {"base": [], "head": args.head_flags.split()}
        rounds = []
        for k in range(args.rounds):
            order = ("base", "head") if k % 2 == 0 else ("head", "base")
            got = {side: run(trees[side], args.data, Path(tmp) / f"{side}-{k}", args.steps, envs[side], flags[side])
                   for side in order}  # fmt: skip
            rounds.append(got)
            print(f"round {k + 1}: base {got['base']['cpu_s']:.1f} s, head {got['head']['cpu_s']:.1f} s CPU",
                  file=sys.stderr)
    ratio = lambda key: statistics.median(r["base"][key] / r["head"][key] for r in rounds)  # noqa: E731
    result = {
        "base": have.stdout.strip(), "head": head, "head_flags": flags["head"], "steps": args.steps,
        "speedup_cpu": ratio("cpu_s"), "speedup_wall": ratio("wall_s"),
        "val_reward_mse": {side: rounds[-1][side]["val_reward_mse"] for side in ("base", "head")},
        "rounds": rounds, "cpu": ckernels.cpu_model(), "cpu_simd": ckernels.simd_flags(),
        "loadavg_end": os.getloadavg(),
        "command": "python benchmarks/update_ab.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }  # fmt: skip
    atomic.write_json(args.json, result)
    print(f"{args.steps} updates, whole process: {result['speedup_cpu']:.3f}x by CPU time, "
          f"{result['speedup_wall']:.3f}x by wall (base {result['base']}, head {head}) -> {args.json}")
    return 0


if __name__ == "__main__":
    _cli.run_main(main)
