"""CI from a clean clone with one core kept busy: does the suite stay green when it cannot have the machine?

    python benchmarks/ci/busy_core.py --commit REV --out benchmarks/ci/busy-core-1.json
    python benchmarks/ci/busy_core.py --commit REV --out benchmarks/ci/ci-epyc-zen4-idle.json --spin 0

Clones this repository at REV into a temporary folder, starts one process that spins on a core for the
whole run (a CPU-bound loop at normal priority, as a training run beside the tests would be), runs
``bash .ci/run`` there (a fresh venv, ruff, ``pytest -q -n 2``) with pytest's slowest durations listed, then
writes OUT: the pass/fail counts, pytest's and the whole run's seconds, the CPU and the load average.
The clone is removed afterwards; OUT is written atomically. Exit code: .ci/run's.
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
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cpu() -> str:
    """``model name`` with family/model and the vector flags that choose the kernels, and the core count."""
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    field = lambda key: next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith(key)), "?")  # noqa: E731
    flags = set(field("flags").split())
    vector = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_tile") if f in flags]
    return (f"{field('model name')} (family {field('cpu family')}, model {field('model')}; {' '.join(vector)}), "
            f"{os.cpu_count()} cores, {platform.machine()}")


def summary(log: str) -> dict[str, object]:
    """Counts and seconds from pytest's last line, e.g. ``680 passed, 5 skipped in 590.65s (0:09:50)``."""
    lines = [ln for ln in log.splitlines() if re.search(r"\b(passed|failed|error)\b.* in [\d.]+s", ln)]
    if not lines:
        return {}
    last = lines[-1]
    found: dict[str, object] = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?)", last)}
    found["pytest_s"] = float(re.search(r" in ([\d.]+)s", last).group(1))
    found["failures"] = re.findall(r"^FAILED (\S+)", log, re.M)
    found["slowest"] = re.findall(r"^([\d.]+s (?:call|setup|teardown)\s+\S+)", log, re.M)[:25]
    return found


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--commit", required=True, help="the revision to clone and test")
    p.add_argument("--out", required=True, type=Path, help="the JSON record to write")
    p.add_argument("--log", type=Path, default=None, help="where to keep .ci/run's output (default: beside OUT)")
    p.add_argument("--spin", type=int, default=1, help="processes spinning on a core each (default 1; 0: idle)")
    args = p.parse_args(argv)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.commit], capture_output=True,
                            text=True)
    if commit.returncode != 0:
        print(f"busy_core.py: error: --commit {args.commit}: not a revision of {ROOT}", file=sys.stderr)
        return 2
    log_path = args.log or args.out.with_suffix(".log")
    work = Path(tempfile.mkdtemp(prefix="busy-ci-"))
    clone = work / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    subprocess.run(["git", "-C", str(clone), "checkout", "-q", args.commit], check=True)
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.spin)]
    load0, t0 = os.getloadavg(), time.monotonic()
    try:
        env = {**os.environ, "PYTEST_ADDOPTS": "--durations=25"}
        with open(log_path, "w") as log:
            ci = subprocess.run(["bash", ".ci/run"], cwd=clone, stdout=log, stderr=subprocess.STDOUT, env=env)
        rc = ci.returncode
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
    wall, load1 = time.monotonic() - t0, os.getloadavg()
    shutil.rmtree(work, ignore_errors=True)
    record = {
        "command": f"python benchmarks/ci/busy_core.py --commit {args.commit} --out {args.out} --spin {args.spin}",
        "commit": commit.stdout.strip(), "cpu": cpu(),
        "load": (f"{args.spin} process(es) spinning on a core each throughout (python -c 'while True: pass'), beside "
                 ".ci/run's two pytest workers" if args.spin else "none of this command's beside .ci/run"),
        "load_average_start": [round(x, 2) for x in load0], "load_average_end": [round(x, 2) for x in load1],
        "rc": rc, "wall_s": round(wall, 1), "pytest_command": "python -m pytest -q -n 2 --durations=25",
        **summary(log_path.read_text()),
    }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(tmp, args.out)
    print(f"{args.out}: rc {rc}, {record.get('passed')} passed, {record.get('failed', 0)} failed, "
          f"pytest {record.get('pytest_s')} s, {wall:.0f} s in all")
    return rc


if __name__ == "__main__":
    sys.exit(main())
