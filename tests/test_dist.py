"""Ray (world_model.dist), on a real local instance: sweeps, parallel collection and sharded policy search.

One instance of 2 CPUs serves the whole test session (the scripts join it with ``--address``); one test
lets ``--workers 2`` start its own. Faults are triggered by file events, never by timers. Ray is required
(the ``dist`` extra, which CI installs): without it these tests fail, they do not skip.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import ray
from conftest import HANG_S, ROOT, fingerprint, one_line_error, run_script, wait_until

from data.store import EpisodeStore

MPC = ["--model", "sim", "--preset", "tiny", "--rerun", "off"]

#: Under ``pytest -n 2`` these tests share one xdist worker, so that one Ray instance serves them all.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="session")
def ray_address() -> Iterator[str]:
    """The GCS address of a local Ray instance of 2 CPUs, for the session."""
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def ray_processes(title: str) -> list[int]:
    """PIDs of the Ray worker processes whose title starts with ``ray::TITLE``."""
    pids = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                cmd = Path(f"/proc/{name}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if cmd.startswith(f"ray::{title}"):
                pids.append(int(name))
    return pids


def wait_for(condition, proc: subprocess.Popen, what: str, folder: Path) -> None:  # noqa: ANN001
    """Until ``condition()``: fails if ``proc`` ends first or nothing under ``folder`` changes for HANG_S."""
    wait_until(condition, what, proc, progress=lambda: fingerprint(folder), poll=0.05)


def results(out: Path) -> dict[str, dict]:
    """Each run's results.json without its timing fields, by run key."""
    found = {}
    for path in sorted(out.glob("*/*/s*/results.json")):
        r = json.loads(path.read_text())
        r.pop("ms_per_decision")
        found[str(path.parent.relative_to(out))] = r
    return found


def test_sweep_on_two_workers_equals_one_worker(tmp_path: Path) -> None:
    grid = ["--job", "run-mpc", "--task", "cartpole-swingup", "--optimizer", "cem", "random", "--seed", "0", "1"]
    flags = ["--", *MPC, "--episodes", "1", "--episode-steps", "80"]
    one = run_script("sweep", *grid, "--out", tmp_path / "one", *flags)
    assert one.returncode == 0, one.stderr[-2000:]
    two = run_script("sweep", *grid, "--out", tmp_path / "two", "--workers", "2", *flags)  # its own instance
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = results(tmp_path / "one"), results(tmp_path / "two")
    assert len(a) == 4
    assert a == b
    where = json.loads((tmp_path / "two" / "cartpole-swingup" / "cem" / "s0" / "attempt.json").read_text())["where"]
    assert where == "ray"


def test_a_killed_worker_is_retried_and_the_grid_completes(tmp_path: Path, ray_address: str) -> None:
    out = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "scripts" / "sweep.py"), "--job", "run-mpc", "--task", "cartpole-swingup",
           "--address", ray_address, "--out", str(out), "--", *MPC, "--episodes", "2", "--episode-steps", "400"]
    run = out / "cartpole-swingup" / "cem" / "s0"
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:  # the file event: the first episode's results are written, the second episode is running
        wait_for(lambda: (run / "results.json").exists(), proc, "first episode", out)
        pid = json.loads((run / "attempt.json").read_text())["pid"]
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=HANG_S)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-2000:]
    final = json.loads((run / "results.json").read_text())
    assert len(final["returns"]) == 2 and (run / "complete.json").exists()
    assert json.loads((run / "attempt.json").read_text())["attempt"] == 2
    aside = list((out / "_partial").glob("cartpole-swingup/cem/s0-*"))
    assert len(aside) == 1, "the killed attempt's output is set aside once, never overwritten"
    partial = json.loads((aside[0] / "results.json").read_text())
    assert partial["returns"] == final["returns"][:1], "the retry replays the same episodes"
    assert [p.name for p in out.glob("cartpole-swingup/cem/*")] == ["s0"], "nothing duplicated"


def test_collection_on_actors_survives_a_killed_actor_and_equals_one_worker(tmp_path: Path, ray_address: str) -> None:
    common = ["--task", "cartpole-swingup", "--episodes", "6", "--episode-steps", "600"]
    one = run_script("collect_data", *common, "--out", tmp_path / "one")
    assert one.returncode == 0, one.stderr[-2000:]
    two = tmp_path / "two"
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "collect_data.py"), *common, "--out", str(two),
                             "--workers", "2", "--address", ray_address],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:  # the file event: the first published episode; the actors are busy with the next ones
        wait_for(lambda: two.is_dir() and any(p.name.startswith("episode-") for p in two.iterdir()), proc,
                 "first episode", tmp_path)
        victims = ray_processes("EpisodeCollector")
        assert victims, "no collector process found"
        os.kill(victims[0], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=HANG_S)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-2000:]
    names = sorted(p.name for p in two.iterdir() if not p.name.startswith("."))
    assert names == sorted(p.name for p in (tmp_path / "one").iterdir() if not p.name.startswith("."))
    assert [e.index for e in EpisodeStore.open(two).entries()] == list(range(6)), "complete, no duplicate index"
    assert (two / "meta.json").read_bytes() == (tmp_path / "one" / "meta.json").read_bytes()
    for name in names:
        if name.startswith("episode-"):
            a, b = np.load(tmp_path / "one" / name), np.load(two / name)
            assert all(np.array_equal(a[k], b[k]) for k in a.files), name


def test_sharded_policy_search_equals_one_worker(tmp_path: Path, ray_address: str) -> None:
    common = ["--task", "cartpole-swingup", "--model", "sim", "--optimizer", "cmaes", "--generations", "3",
              "--population", "8", "--rollouts", "2", "--horizon", "40", "--episodes", "1", "--episode-steps", "400",
              "--rerun", "off"]
    one = run_script("policy_search", *common, "--out", tmp_path / "one")
    assert one.returncode == 0, one.stderr[-2000:]
    two = run_script("policy_search", *common, "--out", tmp_path / "two", "--workers", "2", "--address", ray_address)
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("one", "two"))
    for r in (a, b):
        r.pop("ms_per_decision"), r["search"].pop("seconds")  # noqa: B018
        for row in r["history"]:
            row.pop("seconds")
    assert a == b
    assert (tmp_path / "one" / "policy.pt").read_bytes() != b""


def test_an_unreachable_address_is_one_line_and_starts_nothing(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    r = run_script("sweep", "--job", "run-mpc", "--task", "cartpole-swingup", "--address", "127.0.0.1:9",
                   "--connect-timeout", "1", "--out", out, "--", *MPC)
    assert "no Ray head reachable" in one_line_error(r, 1, "sweep")
    assert not out.exists()
