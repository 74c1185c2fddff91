"""world_model.api: the README's example runs as written, and the online loop steps from Python as the job runs it."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import HANG_S, ROOT, run_script

from world_model.online.loop import PHASES

TINY = {"preset": "tiny", "episode_steps": 160, "seed_episodes": 2, "updates_per_episode": 8, "eval_every": 480}
FLAGS = ["--task", "cartpole-swingup", "--preset", "tiny", "--episode-steps", 160, "--seed-episodes", 2,
         "--updates-per-episode", 8, "--eval-every", 480, "--threads", 1, "--rerun", "off"]  # fmt: skip


def readme_example(title: str = "Python API") -> str:
    """The one Python block of README.md's section ``title``."""
    text = (ROOT / "README.md").read_text()
    section = text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, f"the section should hold one example, found {len(blocks)}"
    return blocks[0]


def test_the_readme_example_runs_as_written_from_the_repository_root(tmp_path: Path) -> None:
    code = readme_example()
    assert len(code.strip().splitlines()) <= 30
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=HANG_S,
                         env={**os.environ, "TMPDIR": str(tmp_path)})  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.splitlines()
    assert [ln.split()[0] for ln in lines] == ["cem", "cmaes", "action", "trained", "tiny"], run.stdout
    assert lines[3].startswith("trained 20 updates"), run.stdout
    left = [p.name for p in tmp_path.iterdir() if not p.name.startswith("torchinductor_")]  # torch's own cache
    assert left == [], f"the example's temporary folder was left behind: {left}"


def test_the_own_environment_example_runs_as_written_and_its_episodes_end(tmp_path: Path) -> None:
    code = readme_example("Your own environment")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=HANG_S,
                         env={**os.environ, "TMPDIR": str(tmp_path)})  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    evals, counts = run.stdout.splitlines()
    assert evals.startswith("evaluations [") and len(json.loads(evals.split(" ", 1)[1])) == 2, run.stdout
    words = counts.split()
    episodes, updates = int(words[1]), int(words[3])
    # episodes end early (the point leaves [-1, 1]) and bring their share of the 30 updates
    assert episodes > 10 and updates < 30 * (episodes - 3) and words[-1] == "True", run.stdout
    left = [p.name for p in tmp_path.iterdir() if not p.name.startswith("torchinductor_")]
    assert left == [], f"the example's temporary folder was left behind: {left}"


def test_the_loop_steps_from_python_as_the_job_runs_it(tmp_path: Path) -> None:
    """api.online_loop, stepped one episode at a time, writes the curve and data of train_agent.py's run with the
    same settings; a second loop on the folder continues it."""
    import torch

    from data.store import EpisodeStore
    from world_model import api

    job = run_script("train_agent", *FLAGS, "--env-steps", 800, "--out", tmp_path / "job")
    assert job.returncode == 0, job.stderr[-2000:]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        loop = api.online_loop("cartpole-swingup", tmp_path / "py", 480, log=lambda line: None, **TINY)
        loop.start()
        assert [r["episodes"] for r in loop.rows] == [1, 2] and loop.step == 0, "the seed episodes, no model update"
        row = loop.episode()
        assert row["episodes"] == 3 and loop.step == 8 and "loss" in row
        assert loop.run().env_steps == 480 and loop.done
        first = json.loads((tmp_path / "py" / "profile.json").read_text())
        again = api.online_loop("cartpole-swingup", tmp_path / "py", 800, log=lambda line: None, **TINY)
        result = again.run()
    finally:
        torch.set_num_threads(threads)
    assert (result.episodes, result.updates) == (5, 24)
    # Where the time went, summed over both loops: every phase, the second loop's on top of the first's.
    prof = json.loads((tmp_path / "py" / "profile.json").read_text())
    assert list(prof["seconds"]) == list(PHASES) and prof["updates"] == 24 and prof["episodes"] == 5
    assert all(prof["seconds"][k] > first["seconds"][k] > 0 for k in ("updates", "train_planning"))
    assert prof["seconds"]["train_env"] >= first["seconds"]["train_env"] > 0
    assert sum(prof["seconds"].values()) <= prof["wall_s"] + 0.05, "within the processes' wall time (+ rounding)"
    table = tmp_path / "profile-table.json"
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "loop_profile.py"), str(tmp_path / "py"),
                           "--json", str(table)], capture_output=True, text=True, cwd=ROOT, timeout=HANG_S)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    row = json.loads(table.read_text())["runs"][0]
    assert row["task"] == "cartpole-swingup" and row["preset"] == "tiny" and abs(sum(row["share"].values()) - 1) < 1e-3
    strip = lambda out: [{k: v for k, v in r.items() if k != "wall_s"} for r in api.read_curve(out / "curve.csv")]  # noqa: E731
    assert strip(tmp_path / "py") == strip(tmp_path / "job")
    a, b = EpisodeStore.open(tmp_path / "job" / "data"), EpisodeStore.open(tmp_path / "py" / "data")
    assert a.indices() == b.indices()
    for i in a.indices():
        assert all((a.load(i)[k] == b.load(i)[k]).all() for k in a.load(i)), f"episode {i} differs"


def test_load_agent_refuses_a_model_of_another_task() -> None:
    from world_model import api
    from world_model.learned.checkpoint import CheckpointError

    env = api.make_env("reacher-easy", episode_steps=40)
    with pytest.raises(CheckpointError, match="cartpole"):
        api.load_agent(ROOT / "benchmarks" / "six-tasks" / "models" / "cartpole-swingup", env)
    with pytest.raises(ValueError, match="unknown optimizer"):
        api.load_agent(ROOT / "benchmarks" / "six-tasks" / "models" / "reacher-easy", env, optimizer="cemm")
