"""The planner's evaluation with the C kernels against the same fast path in eager torch, on this CPU.

    python benchmarks/c_vs_eager.py --json benchmarks/kernels-zen3/c-vs-eager.json

One ``LatentEvaluator.evaluate`` of N candidates ``[N, 12, 1]`` through a PlaNet-size RSSM (random
weights, prior sampled), one torch thread, best and median over ``--rounds`` after a warm-up; each
path in its own process (``LATENT_MPC_KERNELS`` is read once per process), alternating.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from data import atomic

CHILD = """
import json, sys, time, torch
torch.set_num_threads(1)
from world_model.learned import ckernels
from world_model.learned.evaluators import LatentEvaluator
from world_model.presets import PRESETS
from world_model.learned.rssm import RSSM
torch.manual_seed(0)
model = RSSM.from_config(PRESETS["planet"].model, "proprio", (5,), 1).eval()
ev = LatentEvaluator(model, model.initial_state(1), 12, particles=1, seed=0)
c = torch.rand(int(sys.argv[1]), 12, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
ev.evaluate(c)
times = []
for _ in range(int(sys.argv[2])):
    t = time.process_time()
    ev.evaluate(c)
    times.append((time.process_time() - t) * 1e3)
print(json.dumps({"ms": times, "c_kernels": ckernels.load() is not None}))
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, required=True, help="the JSON to write")
    p.add_argument("--rounds", type=int, default=5, help="timed evaluations per process (default 5)")
    p.add_argument("--repeats", type=int, default=3, help="processes per path and size, alternating (default 3)")
    args = p.parse_args(argv)
    from world_model.learned import ckernels

    result: dict = {"command": "python benchmarks/c_vs_eager.py " + " ".join(argv or sys.argv[1:]),
                    "cpu": ckernels.cpu_model(), "cpu_flags": ckernels.simd_flags(),
                    "load_average_start": os.getloadavg(), "sizes": {}}  # fmt: skip
    for n in (100, 1000):
        runs: dict[str, list[float]] = {"c": [], "eager": []}
        for _ in range(args.repeats):
            for path in ("c", "eager"):
                env = {**os.environ, "LATENT_MPC_KERNELS": "1" if path == "c" else "0"}
                out = subprocess.run([sys.executable, "-c", CHILD, str(n), str(args.rounds)], env=env,
                                     capture_output=True, text=True, check=True).stdout  # fmt: skip
                got = json.loads(out.strip().splitlines()[-1])
                assert got["c_kernels"] == (path == "c"), got
                runs[path] += got["ms"]
        result["sizes"][n] = {path: {"best_ms": min(v), "median_ms": statistics.median(v)} for path, v in runs.items()}
        size = result["sizes"][n]
        size["eager_over_c_best"] = size["eager"]["best_ms"] / size["c"]["best_ms"]
        print(n, result["sizes"][n])
    result["load_average_end"] = os.getloadavg()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(args.json, json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
