"""Issue 17's figures: a 6-run sweep on 1 vs 2 workers, Ray's overhead, collection and sharded policy search.

    python benchmarks/dist_bench.py --work DIR --out benchmarks/dist/results.json [--quick]
    python benchmarks/dist_bench.py --work DIR --out benchmarks/dist/sweep-1000.json --sweep-only --episode-steps 1000

Everything runs through the scripts, as a user runs them, on a quiet machine (the load average is
recorded before and after). Measured:

* sweep: ``sweep.py --job run-mpc`` over 6 seeds of CEM through MuJoCo (``--preset cpu``, one episode
  each) with ``--workers 1`` and ``--workers 2``: wall times and their ratio; the per-run seconds each
  mode's runs took (from the outcome lines) show what Ray adds to a run.
* Ray's overhead: starting (and stopping) a local 2-CPU instance, and the round trip of a no-op task
  on a warm instance (mean over 200).
* collection: ``collect_data.py`` episodes/s with 1 and 2 workers.
* policy search: ``policy_search.py --model sim`` generations/s with 1 and 2 shards (seconds per
  generation from its history), the per-candidate cost c = t1 / N, the driver's overhead per
  generation o = t2 − t1 / 2, and the projection for 32 shards, t32 = N c / 32 + o.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def script(name: str, *args: object) -> tuple[float, subprocess.CompletedProcess]:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{name}.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{name} failed ({done.returncode}): {done.stderr[-1500:]}")
    return wall, done


def cpu() -> dict[str, object]:
    info = {"model": platform.processor(), "flags": []}
    try:
        text = Path("/proc/cpuinfo").read_text()
        info["model"] = re.search(r"model name\s*:\s*(.*)", text).group(1).strip()
        flags = set(re.search(r"flags\s*:\s*(.*)", text).group(1).split())
        info["flags"] = sorted(f for f in flags if f.startswith(("avx", "fma", "amx")))
    except (OSError, AttributeError):
        pass
    info["cores"] = os.cpu_count()
    return info


def ray_overhead() -> dict[str, float]:
    import ray

    os.environ.setdefault("RAY_worker_niceness", "0")
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    started = time.perf_counter() - t0

    @ray.remote(num_cpus=1)
    def noop(i: int) -> int:
        return i

    t0 = time.perf_counter()
    ray.get(noop.remote(0))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(200):
        ray.get(noop.remote(i))
    per_task = (time.perf_counter() - t0) / 200
    t0 = time.perf_counter()
    ray.shutdown()
    stopped = time.perf_counter() - t0
    return {"start_s": started, "first_task_s": first, "task_round_trip_ms": per_task * 1000, "stop_s": stopped}


def run_seconds(stdout: str) -> list[float]:
    return [float(m) for m in re.findall(r": return [-\d.]+, (\d+) s", stdout)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True, help="scratch folder for the runs (emptied first)")
    p.add_argument("--out", type=Path, required=True, help="the JSON to write")
    p.add_argument("--quick", action="store_true", help="smaller runs (a smoke test of this script)")
    p.add_argument("--sweep-only", action="store_true", help="only the sweep's 1-vs-2-worker timing")
    p.add_argument("--episode-steps", type=int, default=None,
                   help="env steps of each sweep run's episode (default 504; 200 with --quick)")
    args = p.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    load_before = os.getloadavg()
    result: dict[str, object] = {"command": "python benchmarks/dist_bench.py " + " ".join(sys.argv[1:]),
                                 "cpu": cpu(), "load_before": load_before}  # fmt: skip

    episode_steps = args.episode_steps or (200 if args.quick else 504)
    grid = ["--job", "run-mpc", "--task", "cartpole-swingup", "--seed", *range(6)]
    flags = ["--", "--model", "sim", "--preset", "cpu", "--episodes", 1, "--episode-steps", episode_steps,
             "--rerun", "off"]  # fmt: skip
    sweep = {}
    for workers in (1, 2):
        wall, done = script("sweep", *grid, "--workers", workers, "--out", args.work / f"sweep-w{workers}", *flags)
        sweep[f"workers_{workers}"] = {"wall_s": wall, "run_s": run_seconds(done.stdout)}
    sweep["speedup"] = sweep["workers_1"]["wall_s"] / sweep["workers_2"]["wall_s"]
    result["sweep"] = {"grid": "run-mpc cartpole-swingup cem seeds 0-5, --model sim --preset cpu, 1 episode of "
                               f"{episode_steps} env steps", **sweep}  # fmt: skip
    result["ray_overhead"] = ray_overhead()
    if args.sweep_only:
        return write(args.out, result)

    episodes = 4 if args.quick else 16
    collection = {}
    for workers in (1, 2):
        wall, _ = script("collect_data", "--task", "walker-walk", "--episodes", episodes, "--workers", workers,
                         "--out", args.work / f"data-w{workers}")  # fmt: skip
        # The steady rate, from the episode files' times (Ray's start-up is in wall_s, not here).
        times = sorted(f.stat().st_mtime for f in (args.work / f"data-w{workers}").glob("episode-*.npz"))
        steady = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else None
        collection[f"workers_{workers}"] = {"wall_s": wall, "episodes_per_s": episodes / wall,
                                            "steady_episodes_per_s": steady}  # fmt: skip
    collection["speedup"] = collection["workers_1"]["wall_s"] / collection["workers_2"]["wall_s"]
    one, two = (collection[f"workers_{w}"]["steady_episodes_per_s"] for w in (1, 2))
    collection["steady_speedup"] = two / one if one and two else None
    result["collection"] = {"task": "walker-walk", "episodes": episodes, "episode_steps": 1000, **collection}

    population, generations = 32, 3 if args.quick else 8
    search = {}
    for shards in (1, 2):
        _, _ = script("policy_search", "--task", "walker-walk", "--model", "sim", "--optimizer", "cmaes",
                      "--population", population, "--generations", generations, "--rollouts", 4,
                      "--horizon", 100 if args.quick else 250, "--episodes", 1, "--rerun", "off",
                      "--workers", shards, "--out", args.work / f"ps-w{shards}")  # fmt: skip
        history = json.loads((args.work / f"ps-w{shards}" / "results.json").read_text())["history"]
        # Per generation: differences of the cumulative seconds, the first generation (warm-up) left out.
        steps = [b["seconds"] - a["seconds"] for a, b in zip(history, history[1:], strict=False)]
        per_gen = sorted(steps)[len(steps) // 2]
        search[f"shards_{shards}"] = {"s_per_generation_median": per_gen, "generations_per_s": 1 / per_gen}
    t1, t2 = search["shards_1"]["s_per_generation_median"], search["shards_2"]["s_per_generation_median"]
    c, overhead = t1 / population, t2 - t1 / 2
    t32 = population * c / 32 + overhead
    search.update(speedup_2=t1 / t2, per_candidate_s=c, driver_overhead_s=overhead, projected_t32_s=t32,
                  projected_speedup_32=t1 / t32)
    result["policy_search"] = {"task": "walker-walk", "population": population, "rollouts": 4,
                               "horizon": 100 if args.quick else 250, **search}  # fmt: skip
    return write(args.out, result)


def write(out: Path, result: dict[str, object]) -> int:
    result["load_after"] = os.getloadavg()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, out)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
