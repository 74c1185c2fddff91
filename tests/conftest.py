"""Shared test setup: render through Mesa's EGL (dm-control would otherwise try GLFW, which needs X)."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import subprocess  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Hashable  # noqa: E402
from pathlib import Path  # noqa: E402

from warm_python import run_python  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

HANG_S = 1800.0
"""The one timeout of the suite: a guard against a hung process, never a speed limit. Far longer than any
single run here takes on the slowest, busiest machine the suite has met (waits on progress reset it)."""


def fingerprint(folder: Path) -> frozenset[tuple[str, int, int]]:
    """(path, size, mtime) of every file under ``folder``, hidden temp files included: changes with any write."""
    found = set()
    for p in folder.rglob("*") if folder.exists() else ():
        try:
            st = p.stat()
        except FileNotFoundError:  # a temp file renamed or removed between listing and stat
            continue
        if not p.is_dir():
            found.add((str(p), st.st_size, st.st_mtime_ns))
    return frozenset(found)


def wait_until(condition: Callable[[], bool], what: str, proc: subprocess.Popen | None = None,
               progress: Callable[[], Hashable] | None = None, poll: float = 0.02) -> None:
    """Poll until ``condition()`` holds: an event, never a moment.

    Fails when ``proc`` ends first, or when ``progress()`` (say a folder's fingerprint) has not changed for
    ``HANG_S`` seconds: nothing is happening any more, however slow the machine. Without ``progress``, when
    ``HANG_S`` pass in all."""
    seen, since = (progress() if progress else None), time.monotonic()
    while not condition():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process ended first (exit code {proc.returncode})")
        if progress is not None and (now := progress()) != seen:
            seen, since = now, time.monotonic()
        assert time.monotonic() - since < HANG_S, f"{what}: nothing progressed for {HANG_S:.0f} s"
        time.sleep(poll)


def run_script(name: str, *args: object, timeout: float = HANG_S, env: dict[str, str] | None = None
               ) -> subprocess.CompletedProcess:
    """``python scripts/NAME.py ARGS`` from the project root, output captured (forked: warm_python.py)."""
    return run_python([ROOT / "scripts" / f"{name}.py", *args], timeout=timeout, env=env, cwd=ROOT)


def one_line_error(run: subprocess.CompletedProcess, code: int, script: str | None = None) -> str:
    """The single stderr line of a run that failed with ``code`` and no traceback."""
    assert run.returncode == code, (run.returncode, run.stderr[-2000:])
    assert "Traceback" not in run.stderr, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    if script is not None:
        assert lines[0].startswith(f"{script}.py: error: "), lines[0]
    return lines[0]


def train_flag_is_kept(data: Path, tmp_path: Path, flags: list[str], key: str) -> None:
    """A train_model run with ``flags`` (the last pair ``--NAME on``) keeps ``train_config[key]`` in its checkpoint,
    refuses ``--NAME off`` on ``--resume``, and resumes bit for bit what one uninterrupted run computes."""
    import torch

    flag = flags[-2]
    out = tmp_path / "run"
    common = ["--data", data, "--out", out, "--preset", "tiny", "--rerun", "off", "--threads", "1"]
    r = run_script("train_model", *common, "--steps", 3, *flags)
    assert r.returncode == 0, r.stderr[-2000:]
    assert torch.load(out / "latest.pt", weights_only=False)["train_config"][key] is True
    refused = run_script("train_model", *common, "--steps", 5, flag, "off", "--resume")
    assert f"{flag} False differs from the run" in one_line_error(refused, 2, "train_model")
    resumed = run_script("train_model", *common, "--steps", 5, "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    straight = tmp_path / "straight"
    r = run_script("train_model", *[straight if x == out else x for x in common], "--steps", 5, *flags)
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = (torch.load(d / "latest.pt", weights_only=False) for d in (out, straight))
    for k, v in a["model"].items():  # resumed = uninterrupted, bit for bit (Adam's state included)
        assert torch.equal(v, b["model"][k]), k


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 random cartpole-swingup episodes of 160 env steps (20 decisions each), collected by the script."""
    data = tmp_path_factory.mktemp("tiny") / "data"
    r = run_script("collect_data", "--task", "cartpole-swingup", "--episodes", 4, "--episode-steps", 160,
                   "--out", data)
    assert r.returncode == 0, r.stderr
    return data


@pytest.fixture(scope="session")
def tiny_model(tiny_dataset: Path) -> Path:
    """A tiny RSSM trained 30 steps on ``tiny_dataset`` by train_model.py: its OUT folder."""
    out = tiny_dataset.parent / "model"
    r = run_script("train_model", "--data", tiny_dataset, "--out", out, "--steps", 30, "--preset", "tiny",
                   "--rerun", "off")
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.fixture(scope="session")
def tiny_value_model(tiny_dataset: Path) -> Path:
    """A tiny RSSM with a value head, trained 2 steps on ``tiny_dataset`` by train_model.py: its OUT folder (for
    the benchmarks that plan with a model's own budget, as the loop's value models do)."""
    out = tiny_dataset.parent / "value-model"
    r = run_script("train_model", "--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off",
                   "--threads", "1", "--steps", 2, "--value", "on")  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--stress-out", type=Path, default=None,
                     help="folder where the stress kill loops write their reports as JSON (BENCHMARKS.md's table)")


@pytest.fixture
def stress_out(request: pytest.FixtureRequest) -> Path | None:
    return request.config.getoption("--stress-out")
