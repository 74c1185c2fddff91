"""Crash safety, by killing real processes: collect-data, train-model and the online loop (train_agent).

``kill_loop`` starts a script as a subprocess (always the command a user would rerun after a crash:
collect-data appends, the others ``--resume``) on a run too long to finish during the loop, waits for new
progress since the previous signal (one more episode or checkpointed step than was on disk), lets it run a
random number of further writes (seeded), and sends SIGKILL — or SIGINT, after which the process must exit
with 130 and without a traceback. After every signal it checks what is on disk: every episode file loads and
validates, meta.json is intact, the newest checkpoint loads, and the counters (episodes, env steps, model
steps, curve rows) never go backwards and agree with each other. Then the resumed run finishes a little past
where the loop left it, and its result must be bit-identical to an uninterrupted run's of the same length:
nothing lost, nothing counted twice.

Every signal of the plan is delivered, on a slow machine as on a fast one: the loop waits on progress,
never on the clock (a wait fails only when nothing at all changes for ``HANG_S`` seconds).

The default run does a few signals per script; ``pytest -m stress tests/test_crash_safety.py`` does
20 SIGKILLs and 5 SIGINTs per script (a few minutes) and prints how many each survived (with
``--stress-out DIR``, also as DIR/SCRIPT.json: BENCHMARKS.md's kill table).
"""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import HANG_S, ROOT, fingerprint, wait_until

from data.store import EpisodeStore
from world_model.learned.checkpoint import load_model, read_checkpoint

CARTPOLE = ["--task", "cartpole-swingup"]
ENDLESS = 10**6
"""The kill loop's run length (episodes, steps, env steps): far more than the loop reaches, so the run never
finishes before the plan's last signal; the comparison then resumes to a length just past where it stopped."""


# ---------------------------------------------------------------------------------------------- harness


@dataclass
class Target:
    """One script under the kill loop."""

    name: str
    argv: list[str]
    """Arguments of ``scripts/NAME.py``: the command that starts the run and continues it after a crash."""
    folder: Path
    """Where it writes (watched for progress and for the writes before each signal)."""
    check: Callable[[], dict[str, int]]
    """Validate everything on disk (raise on damage) and return the counters, which must never decrease."""
    progress: Callable[[], int]
    """A cheap count of what is done and kept on disk (finished episodes, logged steps): each signal waits
    until it exceeds its value at the previous signal."""
    writes: int
    """After that progress, wait for 0..writes-1 further changes to the folder (seeded) ..."""
    span: float
    """... then up to this many seconds more (uniform; it only moves where the signal lands)."""
    after_sigint: Callable[[dict[str, int]], None] = lambda counters: None
    """Extra checks once a SIGINT'd process has exited (that it saved what it could)."""


@dataclass
class Report:
    signals: list[str] = field(default_factory=list)
    counters: list[dict[str, int]] = field(default_factory=list)
    seconds: float = 0.0

    def write(self, folder: Path | None, name: str) -> None:
        """The report as ``folder/NAME.json`` (atomically), when ``--stress-out`` gave a folder."""
        if folder is None:
            return
        folder.mkdir(parents=True, exist_ok=True)
        kills, ints = self.signals.count("SIGKILL"), self.signals.count("SIGINT")
        tmp = folder / f".{name}.json.tmp"
        tmp.write_text(json.dumps({"script": name, "sigkill": kills, "sigint": ints, "seconds": self.seconds,
                                   "signals": self.signals, "last": self.counters[-1] if self.counters else {},
                                   "load_average": os.getloadavg()}, indent=1) + "\n")  # fmt: skip
        os.replace(tmp, folder / f"{name}.json")

    def summary(self, name: str) -> str:
        kills, ints = self.signals.count("SIGKILL"), self.signals.count("SIGINT")
        last = self.counters[-1] if self.counters else {}
        return f"{name}: survived {kills} SIGKILL + {ints} SIGINT with zero loss in {self.seconds:.0f} s; last {last}"


def default_sigint() -> None:
    """In the child before exec: SIGINT as in a foreground process. A test run started in the background
    (``cmd &`` in a script) inherits SIGINT ignored, and a SIGINT landing before the script installs
    its handler (during imports) would then be ignored instead of interrupting."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def progressed(target: Target, proc: subprocess.Popen, done: int, writes: int, what: str) -> None:
    """Wait until the run has kept more than ``done`` (new progress), then for ``writes`` more folder changes."""
    what = f"{target.name} before {what}"
    watch = lambda: fingerprint(target.folder)  # noqa: E731
    wait_until(lambda: target.progress() > done, what, proc, progress=watch)
    for _ in range(writes):
        before = watch()
        wait_until(lambda b=before: watch() != b, what, proc, progress=watch)


def kill_loop(target: Target, kills: int, interrupts: int, seed: int) -> Report:
    """Start, signal, check, repeat: ``kills`` SIGKILLs and ``interrupts`` SIGINTs in a seeded order, every one
    of them delivered (the run is too long to end first, and each wait is for progress, not for time)."""
    rng = random.Random(seed)
    plan = ["SIGKILL"] * kills + ["SIGINT"] * interrupts
    rng.shuffle(plan)
    report, start = Report(), time.monotonic()
    previous = target.check()
    log = target.folder.parent / f"{target.name}-stderr.log"
    for sig in plan:
        done = target.progress()
        with open(log, "w") as err:
            proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / f"{target.name}.py"), *target.argv],
                                    cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err, preexec_fn=default_sigint)
        try:
            # Mostly after new progress and a random number of further writes (so signals land all along
            # the run: mid-episode, mid-write, mid-update); one SIGKILL in five at any moment from the start
            # (imports, opening the folder, fast-forwarding on resume).
            early = sig == "SIGKILL" and rng.random() < 0.2
            if not early:
                progressed(target, proc, done, rng.randrange(target.writes), f"{sig} #{len(report.signals) + 1}")
            time.sleep(rng.uniform(0, 2.0 if early else target.span))
            assert proc.poll() is None, f"{target.name} ended ({proc.returncode}) first: {log.read_text()[-2000:]}"
            proc.send_signal(signal.SIGKILL if sig == "SIGKILL" else signal.SIGINT)
            code = proc.wait(timeout=HANG_S)  # a hang guard: how fast it stops is not the question
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        stderr = log.read_text()
        if sig == "SIGINT":
            assert code == 130, (code, stderr[-2000:])
            assert "Traceback" not in stderr, stderr[-3000:]
        else:
            assert code == -signal.SIGKILL, (code, stderr[-2000:])
        now = target.check()
        if sig == "SIGINT":
            target.after_sigint(now)
        backwards = {k: (previous[k], v) for k, v in now.items() if v < previous.get(k, 0)}
        assert not backwards, f"after {sig} #{len(report.signals) + 1}: counters went backwards {backwards}"
        report.signals.append(sig)
        report.counters.append(now)
        previous = now
    report.seconds = time.monotonic() - start
    return report


def script(name: str, *args: object) -> subprocess.CompletedProcess:
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{name}.py"), *map(str, args)], cwd=ROOT,
                         capture_output=True, text=True, timeout=HANG_S)
    assert run.returncode == 0, run.stderr[-3000:]
    return run


class Background:
    """An uninterrupted reference run, started now and waited for later (beside the resumed run's end)."""

    def __init__(self, name: str, *args: object) -> None:
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / f"{name}.py"), *map(str, args)],
                                     cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def wait(self) -> None:
        _, err = self.proc.communicate(timeout=HANG_S)
        assert self.proc.returncode == 0, err[-3000:]


# ---------------------------------------------------------------------------------------------- checks on disk


def check_dataset(root: Path, meta: dict[str, object]) -> dict[str, int]:
    """Every episode loads and validates, indices are 0..n-1 (no gap, no duplicate), meta.json unchanged."""
    if not (root / "meta.json").exists():  # killed before the dataset was created
        assert not list(root.glob("episode-*")) if root.exists() else True
        return {"episodes": 0, "env_steps": 0}
    store = EpisodeStore.open(root)
    n = store.verify()
    assert store.indices() == list(range(n)), store.indices()
    found = json.loads((root / "meta.json").read_text())
    meta.setdefault("meta", found)
    assert found == meta["meta"], "meta.json changed"
    return {"episodes": n, "env_steps": store.num_env_steps}


def episode_files(root: Path) -> int:
    """Finished episodes in a dataset folder (each appears at once, by a rename)."""
    return len(list(root.glob("episode-*.npz"))) if root.exists() else 0


def check_checkpoint(out: Path) -> int:
    """The newest checkpoint's step (0 if none yet), after loading it as a model."""
    if not (out / "latest.pt").exists():
        return 0
    payload = read_checkpoint(out)
    model, spec = load_model(out)
    assert all(torch.isfinite(p).all() for p in model.state_dict().values())
    return int(payload["step"])


def metrics_steps(out: Path) -> list[int]:
    """Steps logged in metrics.jsonl; only the last line may be cut short (a kill mid-append)."""
    path = out / "metrics.jsonl"
    if not path.exists():
        return []
    lines = path.read_text().split("\n")
    steps = []
    for i, line in enumerate(lines):
        try:
            steps.append(int(json.loads(line)["step"]))
        except json.JSONDecodeError:
            assert i == len(lines) - 1, f"metrics.jsonl line {i + 1} of {len(lines)} is broken: {line!r}"
    assert steps == sorted(set(steps)), f"metrics steps repeat or go back: {steps}"
    return steps


def read_curve(out: Path) -> list[dict[str, str]]:
    if not (out / "curve.csv").exists():
        return []
    with open(out / "curve.csv", newline="") as f:
        return list(csv.DictReader(f))


def same_datasets(a: Path, b: Path) -> None:
    sa, sb = EpisodeStore.open(a), EpisodeStore.open(b)
    assert sa.indices() == sb.indices(), (sa.indices(), sb.indices())
    for i in sa.indices():
        ea, eb = sa.load(i), sb.load(i)
        assert ea.keys() == eb.keys() and all(np.array_equal(ea[k], eb[k]) for k in ea), f"episode {i} differs"


# ---------------------------------------------------------------------------------------------- collect-data


def collect_target(folder: Path, span: float) -> Target:
    out, meta = folder / "data", {}
    return Target("collect_data", [*CARTPOLE, "--episode-steps", "400", "--episodes", str(ENDLESS), "--out", str(out)],
                  out, lambda: check_dataset(out, meta), lambda: episode_files(out), writes=3, span=span)


def crash_collect(tmp: Path, kills: int, interrupts: int, seed: int) -> Report:
    target = collect_target(tmp, span=0.3)
    report = kill_loop(target, kills, interrupts, seed)
    n = target.check()["episodes"]
    whole = Background("collect_data", *CARTPOLE, "--episode-steps", 400, "--episodes", n + 1, "--out", tmp / "whole")
    script("collect_data", *CARTPOLE, "--episode-steps", 400, "--episodes", 1, "--out", target.folder)
    assert target.check()["episodes"] == n + 1
    whole.wait()
    same_datasets(target.folder, tmp / "whole")  # episode k is the same whatever run wrote it
    return report


def test_collect_data_survives_kills(tmp_path: Path) -> None:
    report = crash_collect(tmp_path, kills=3, interrupts=1, seed=1)
    assert report.signals.count("SIGKILL") == 3 and report.signals.count("SIGINT") == 1, report.signals
    print(report.summary("collect_data"))


# ---------------------------------------------------------------------------------------------- train-model

EVERY = 5
TRAIN = ["--eval-every", str(EVERY), "--checkpoint-every", str(EVERY), "--preset", "tiny", "--threads", "1",
         "--val-fraction", "0.25", "--val-batches", "1", "--rerun", "off"]


def train_target(data: Path, folder: Path, span: float) -> Target:
    out = folder / "model"

    def check() -> dict[str, int]:
        step = check_checkpoint(out)
        metrics_steps(out)
        return {"model_steps": step}

    def logged() -> int:  # steps validated and logged (a cut last line does not count)
        path = out / "metrics.jsonl"
        return sum(1 for line in path.read_text().split("\n") if line.endswith("}")) if path.exists() else 0

    def after_sigint(counters: dict[str, int]) -> None:  # Ctrl-C saves the step it stopped at
        assert counters["model_steps"] >= max(metrics_steps(out), default=0)

    argv = ["--data", str(data), "--out", str(out), "--steps", str(ENDLESS), "--resume", *TRAIN]
    return Target("train_model", argv, out, check, logged, writes=6, span=span, after_sigint=after_sigint)


def crash_train(data: Path, tmp: Path, kills: int, interrupts: int, seed: int) -> Report:
    target = train_target(data, tmp, span=0.3)
    report = kill_loop(target, kills, interrupts, seed)
    steps = (target.check()["model_steps"] // EVERY + 2) * EVERY  # a little past the loop's end, on the grid
    whole = Background("train_model", "--data", data, "--out", tmp / "whole", "--steps", steps, *TRAIN)
    script("train_model", *[str(steps) if a == str(ENDLESS) else a for a in target.argv])
    whole.wait()
    a, b = torch.load(tmp / "whole" / "latest.pt"), torch.load(target.folder / "latest.pt")
    assert a["step"] == b["step"] == steps
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), f"{k} differs from the uninterrupted run"
    for k, v in a["optimizer"]["state"].items():
        assert all(torch.equal(v[s], b["optimizer"]["state"][k][s]) for s in v), f"Adam state {k} differs"
    whole = (tmp / "whole" / "metrics.jsonl").read_text()
    assert (target.folder / "metrics.jsonl").read_text() == whole  # every step logged once, same values
    return report


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = tmp_path_factory.mktemp("crash") / "data"
    script("collect_data", *CARTPOLE, "--episodes", 4, "--episode-steps", 160, "--out", data)
    return data


def test_train_model_survives_kills(dataset: Path, tmp_path: Path) -> None:
    report = crash_train(dataset, tmp_path, kills=3, interrupts=1, seed=2)
    assert report.signals.count("SIGKILL") == 3 and report.signals.count("SIGINT") == 1, report.signals
    print(report.summary("train_model"))


# ---------------------------------------------------------------------------------------------- the online loop

S, C, EPISODE = 2, 8, 160
AGENT = [*CARTPOLE, "--episode-steps", str(EPISODE), "--seed-episodes", str(S), "--updates-per-episode", str(C),
         "--eval-every", "480", "--preset", "tiny", "--threads", "1", "--rerun", "off"]


def agent_target(folder: Path, span: float) -> Target:
    out, meta = folder / "agent", {}

    def check() -> dict[str, int]:
        data = check_dataset(out / "data", meta)
        step, n = check_checkpoint(out), data["episodes"]
        # Planned episode j follows (j + 1)·C updates, saved before it is played; training never runs
        # more than one block ahead of the data.
        if n > S:
            assert (n - S) * C <= step <= (n - S + 1) * C, (n, step)
        else:
            assert step <= (C if n == S else 0), (n, step)
        rows = read_curve(out)
        assert [int(r["episodes"]) for r in rows] == list(range(1, len(rows) + 1)), rows
        assert len(rows) <= n, (len(rows), n)
        return {**data, "model_steps": step, "curve_rows": len(rows)}

    argv = [*AGENT, "--env-steps", str(ENDLESS), "--out", str(out), "--resume"]
    return Target("train_agent", argv, out, check, lambda: episode_files(out / "data"), writes=8, span=span)


def crash_agent(tmp: Path, kills: int, interrupts: int, seed: int) -> Report:
    target = agent_target(tmp, span=1.0)
    report = kill_loop(target, kills, interrupts, seed)
    env_steps = (target.check()["episodes"] + 1) * EPISODE  # one episode past the loop's end
    whole = Background("train_agent", *AGENT, "--env-steps", env_steps, "--out", tmp / "whole")
    script("train_agent", *[str(env_steps) if a == str(ENDLESS) else a for a in target.argv])
    target.check()
    whole.wait()
    same_datasets(target.folder / "data", tmp / "whole" / "data")
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in read_curve(tmp / "whole")]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in read_curve(target.folder)] == strip
    assert check_checkpoint(tmp / "whole") == check_checkpoint(target.folder)
    return report


def test_online_loop_survives_kills(tmp_path: Path) -> None:
    report = crash_agent(tmp_path, kills=2, interrupts=1, seed=3)
    assert report.signals.count("SIGKILL") == 2 and report.signals.count("SIGINT") == 1, report.signals
    print(report.summary("train_agent"))


# ---------------------------------------------------------------------------------------------- stress

STRESS_KILLS, STRESS_INTERRUPTS = 20, 5


@pytest.mark.stress
def test_stress_collect_data(tmp_path: Path, stress_out: Path | None) -> None:
    report = crash_collect(tmp_path, STRESS_KILLS, STRESS_INTERRUPTS, seed=11)
    report.write(stress_out, "collect_data")
    print(report.summary("collect_data"))
    assert len(report.signals) == STRESS_KILLS + STRESS_INTERRUPTS, report.signals


@pytest.mark.stress
def test_stress_train_model(dataset: Path, tmp_path: Path, stress_out: Path | None) -> None:
    report = crash_train(dataset, tmp_path, STRESS_KILLS, STRESS_INTERRUPTS, seed=12)
    report.write(stress_out, "train_model")
    print(report.summary("train_model"))
    assert len(report.signals) == STRESS_KILLS + STRESS_INTERRUPTS, report.signals


@pytest.mark.stress
def test_stress_online_loop(tmp_path: Path, stress_out: Path | None) -> None:
    report = crash_agent(tmp_path, STRESS_KILLS, STRESS_INTERRUPTS, seed=13)
    report.write(stress_out, "train_agent")
    print(report.summary("train_agent"))
    assert len(report.signals) == STRESS_KILLS + STRESS_INTERRUPTS, report.signals
