"""A/B timing of builds of world_model/learned/kernels.c on the PlaNet planning problem (a developer's tool).

    python benchmarks/kernel_ab.py HEAD~1 world_model/learned/kernels.c      # a git revision against the working copy
    python benchmarks/kernel_ab.py --profile world_model/learned/kernels.c   # TSC cycles per stage of a step

Each source (a file, or a git revision whose kernels.c is taken) is built with the flags the project uses
(``ckernels.flags()``) and loaded side by side in this process; one evaluation of the population (N rows,
H steps, prior noise, random PlaNet-size weights) is then timed per source in alternating rounds, so that
the shared machine's drift hits all alike, by process CPU time, one torch thread. It prints the best and
median per source and the largest difference of their rewards from the first source's. ``--profile``
builds with -DLATENT_MPC_PROFILE (x86) and prints the time-stamp-counter cycles per imagined transition
of each stage, the best of the rounds for each, and their sum. Older revisions are driven with the
current weight packing (``fast.pack_weights``): a layout change would show in the rewards column.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from data import atomic
from world_model.bench import planner_bench as pb
from world_model.learned import ckernels, fast

STAGES = ("gru_input", "gru", "prior_1", "prior_2+sample") + tuple(f"head_{i}" for i in range(ckernels.MAX_HEAD))


def source_text(spec: str) -> bytes:
    """The kernels.c of ``spec``: a file path, or a git revision of this repository."""
    path = Path(spec)
    if path.is_file():
        return path.read_bytes()
    root = Path(__file__).resolve().parents[1]
    for where in ("world_model/learned/kernels.c", "world_model/kernels.c"):  # its place since session 5, before
        proc = subprocess.run(["git", "-C", str(root), "show", f"{spec}:{where}"], capture_output=True)
        if proc.returncode == 0:
            return proc.stdout
    raise SystemExit(f"kernel_ab: {spec!r} is neither a file nor a git revision with world_model/learned/kernels.c")


def build(text: bytes, out_dir: Path, i: int, profile: bool) -> ctypes.CDLL:
    src, lib_path = out_dir / f"kernels_{i}.c", out_dir / f"kernels_{i}.so"
    src.write_bytes(text)
    flags = [*ckernels.flags(), *(["-DLATENT_MPC_PROFILE"] if profile else [])]
    subprocess.run([ckernels.compiler() or "cc", *flags, "-o", str(lib_path), str(src)], check=True)
    return ckernels.open_library(lib_path)


def profile_counters(lib: ctypes.CDLL) -> ctypes.Array | None:
    """The build's ``rssm_profile_cycles`` (None for a kernels.c from before the profile stages existed)."""
    try:
        return (ctypes.c_uint64 * len(STAGES)).in_dll(lib, "rssm_profile_cycles")
    except ValueError:
        return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sources", nargs="+", help="kernels.c files or git revisions")
    p.add_argument("--rounds", type=int, default=15, help="alternating rounds (default 15)")
    p.add_argument("--population", type=int, default=1000, help="rows N (default 1000)")
    p.add_argument("--horizon", type=int, default=12, help="steps H (default 12)")
    p.add_argument("--profile", action="store_true", help="cycles per stage (-DLATENT_MPC_PROFILE builds)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures, the CPU and the flags here")
    args = p.parse_args()
    torch.set_num_threads(1)  # the profile counters are shared by threads; times are per core anyway
    model = pb.planet_model()
    f = fast.fused_weights(model)
    B, H = args.population, args.horizon
    g = torch.Generator().manual_seed(0)
    belief = pb.random_belief(model, 1)
    h0, z0 = belief.deter.expand(B, -1), belief.stoch.expand(B, -1)
    actions = torch.rand(B, H, model.action_dim, generator=g) * 2 - 1
    noise = torch.randn(H, B, model.stoch_size, generator=g)
    with tempfile.TemporaryDirectory() as tmp:
        libs = [build(source_text(s), Path(tmp), i, args.profile) for i, s in enumerate(args.sources)]
        counters = [profile_counters(lib) if args.profile else None for lib in libs]
        rewards = [torch.empty(B, H) for _ in libs]
        times: list[list[float]] = [[] for _ in libs]
        stages: list[list[list[float]]] = [[] for _ in libs]
        for k in range(args.rounds + 1):  # round 0 warms up
            order = range(len(libs)) if k % 2 == 0 else reversed(range(len(libs)))
            for i in order:
                if counters[i] is not None:
                    ctypes.memset(counters[i], 0, ctypes.sizeof(counters[i]))
                t = time.process_time()
                fast._imagine_c(libs[i], f, h0, z0, actions, noise, rewards[i], None)
                t = time.process_time() - t
                if k:
                    times[i].append(t * 1e3)
                    if counters[i] is not None:
                        stages[i].append([c / (B * H) for c in counters[i]])
    width = max(len(s) for s in args.sources)
    report: dict = {"command": "python benchmarks/kernel_ab.py " + " ".join(sys.argv[1:]), "cpu": ckernels.cpu_model(),
                    "cpu_flags": ckernels.simd_flags(), "cflags": list(ckernels.flags()), "population": B, "horizon": H,
                    "rounds": args.rounds, "sources": []}  # fmt: skip
    for i, s in enumerate(args.sources):
        diff = (rewards[i] - rewards[0]).abs().max().item()
        print(f"{s:{width}s}  best {min(times[i]):7.2f} ms  median {statistics.median(times[i]):7.2f} ms  "
              f"max |reward - first's| {diff:.2e}")  # fmt: skip
        report["sources"].append({"source": s, "best_ms": min(times[i]), "median_ms": statistics.median(times[i]),
                                  "max_reward_diff_to_first": diff})  # fmt: skip
    if args.profile:
        n_stage = 4 + len(f.reward)
        print("TSC cycles per imagined transition, best of the rounds:")
        print(" " * width + "".join(f"{name:>15s}" for name in STAGES[:n_stage]) + "  sum of stages")
        for i, s in enumerate(args.sources):
            if not stages[i]:
                print(f"{s:{width}s}  (no profile stages in this kernels.c)")
                continue
            best = [min(r[j] for r in stages[i]) for j in range(n_stage)]
            print(f"{s:{width}s}" + "".join(f"{c:15.0f}" for c in best) + f"{sum(best):15.0f}")
            report["sources"][i]["tsc_cycles_per_transition"] = dict(zip(STAGES[:n_stage], best, strict=True))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_text(args.json, json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
