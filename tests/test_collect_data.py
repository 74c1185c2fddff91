"""data.collect and scripts/collect_data.py end to end: layout, appending, determinism, one-line errors."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import HANG_S, fingerprint, wait_until
from warm_python import run_python

from data.collect import episode_seeds, random_policy, run_episode
from data.envs import make_env
from data.store import EpisodeStore

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "collect_data.py"


def collect(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return run_python([SCRIPT, *args], timeout=HANG_S, env=env, cwd=ROOT)


def test_run_episode_layout() -> None:
    env = make_env("cartpole-swingup", seed=0, episode_steps=40)
    ep = run_episode(env, lambda obs: np.array([3.0], np.float32))  # out of bounds: recorded as executed
    assert set(ep) == {"obs", "action", "reward", "terminated"}
    assert ep["obs"].shape == (6, 5) and ep["action"].shape == (6, 1) and ep["reward"].shape == (6,)
    assert ep["action"][0] == 0 and ep["reward"][0] == 0 and (ep["action"][1:] == 1.0).all()
    # row t: the action after obs t-1, its reward, and obs t — replayed step by step
    replay = make_env("cartpole-swingup", seed=0, episode_steps=40)
    np.testing.assert_array_equal(replay.reset(), ep["obs"][0])
    for t in range(1, 6):
        obs, reward, _ = replay.step(ep["action"][t])
        np.testing.assert_array_equal(obs, ep["obs"][t])
        assert np.float32(reward) == ep["reward"][t]
    with pytest.raises(ValueError, match="policy returned an action of shape"):
        run_episode(env, lambda obs: np.zeros(3))


def test_random_policy_is_seeded_and_within_bounds() -> None:
    env = make_env("cheetah-run", episode_steps=8)
    a, b, c = random_policy(env, 1), random_policy(env, 1), random_policy(env, 2)
    xs = np.stack([a(None) for _ in range(50)])
    np.testing.assert_array_equal(xs, np.stack([b(None) for _ in range(50)]))
    assert not np.array_equal(xs[0], c(None))
    assert xs.dtype == np.float32 and (xs >= -1).all() and (xs <= 1).all() and xs.std() > 0.3
    assert episode_seeds(0, 1) == episode_seeds(0, 1) != episode_seeds(0, 2) != episode_seeds(1, 1)


def test_collect_appends_and_continues_deterministically(tmp_path: Path) -> None:
    out = tmp_path / "c"
    first = collect("--task", "cartpole-swingup", "--episodes", "2", "--episode-steps", "40", "--out", str(out))
    assert first.returncode == 0, first.stderr
    assert re.fullmatch(
        rf"collected 2 episodes \(80 env steps\) of cartpole-swingup to {re.escape(str(out))}: "
        r"mean return -?\d+\.\d ± \d+\.\d; dataset now holds 2 episodes\n",
        first.stdout,
    ), first.stdout
    second = collect("--task", "cartpole-swingup", "--episodes", "2", "--episode-steps", "40", "--out", str(out))
    assert second.returncode == 0, second.stderr
    assert second.stdout.endswith("dataset now holds 4 episodes\n")
    store = EpisodeStore.open(out)
    assert [p.name for p in store.paths()] == [f"episode-{i:06d}-5.npz" for i in range(4)]
    assert store.meta.task == "cartpole-swingup" and store.meta.action_repeat == 8
    # 2 + 2 episodes are the same as 4 at once: each episode's seeds come from (seed, index)
    once = tmp_path / "once"
    assert (
        collect("--task", "cartpole-swingup", "--episodes", "4", "--episode-steps", "40", "--out", str(once)).returncode
        == 0
    )
    other = EpisodeStore.open(once)
    eps = [store.load(i) for i in range(4)]
    for i in range(4):
        for k, v in other.load(i).items():
            np.testing.assert_array_equal(v, eps[i][k])
    assert not np.array_equal(eps[0]["obs"][0], eps[1]["obs"][0])  # episodes differ from one another


def test_collect_pixels(tmp_path: Path) -> None:
    run = collect("--task", "cup-catch", "--episodes", "1", "--episode-steps", "16", "--pixels", "--out", str(tmp_path))
    assert run.returncode == 0, run.stderr
    store = EpisodeStore.open(tmp_path)
    assert (store.meta.task, store.meta.obs_kind, store.meta.obs_shape) == ("ball_in_cup-catch", "pixels", (64, 64, 3))
    ep = store.load(0)
    assert ep["pixels"].shape == (5, 64, 64, 3) and ep["pixels"].dtype == np.uint8


def one_line_error(run: subprocess.CompletedProcess, code: int) -> str:
    assert run.returncode == code, (run.returncode, run.stderr)
    assert "Traceback" not in run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith("collect_data.py: error: ")
    return lines[0]


def test_usage_errors_exit_2_with_one_line(tmp_path: Path) -> None:
    out = str(tmp_path / "d")
    line = one_line_error(collect("--task", "cartpole-swingupp", "--episodes", "1", "--out", out), 2)
    assert "unknown task 'cartpole-swingupp'; closest: cartpole-swingup" in line
    assert not (tmp_path / "d").exists()
    assert "--episodes" in one_line_error(collect("--task", "cartpole-swingup", "--episodes", "0", "--out", out), 2)
    line = one_line_error(
        collect("--task", "cartpole-swingup", "--episodes", "1", "--episode-steps", "50", "--out", out), 2
    )
    assert "--episode-steps 50 must be a multiple of the action repeat 8" in line
    assert "required" in one_line_error(collect("--task", "cartpole-swingup"), 2)
    (tmp_path / "file").write_text("x")
    assert "not a folder" in one_line_error(
        collect("--task", "cartpole-swingup", "--episodes", "1", "--out", str(tmp_path / "file")), 2
    )


def test_mismatched_dataset_is_refused(tmp_path: Path) -> None:
    base = ["--task", "cartpole-swingup", "--episodes", "1", "--episode-steps", "8", "--out", str(tmp_path)]
    assert collect(*base).returncode == 0
    line = one_line_error(collect(*base, "--action-repeat", "4"), 2)
    assert "meta.json" in line and "action_repeat 8 vs 4" in line
    assert EpisodeStore.open(tmp_path).num_episodes == 1


def test_pixels_without_renderer_exit_1(tmp_path: Path) -> None:
    env = {**os.environ, "MUJOCO_GL": "off"}
    env.pop("PYOPENGL_PLATFORM", None)
    args = [
        "--task",
        "cartpole-swingup",
        "--episodes",
        "1",
        "--episode-steps",
        "8",
        "--pixels",
        "--out",
        str(tmp_path / "p"),
    ]
    line = one_line_error(collect(*args, env=env), 1)
    assert "--pixels: cannot render cartpole-swingup" in line
    assert not (tmp_path / "p").exists()


def test_killed_collection_keeps_finished_episodes_and_resumes(tmp_path: Path) -> None:
    import signal

    args = ["--task", "cartpole-swingup", "--episodes", "200", "--episode-steps", "400", "--out", str(tmp_path)]
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPT), *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:  # the event: two finished episodes
        wait_until(lambda: len(list(tmp_path.glob("episode-*.npz"))) >= 2, "two episodes", proc,
                   progress=lambda: fingerprint(tmp_path))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=HANG_S)
    store = EpisodeStore.open(tmp_path)
    n = store.verify()  # every visible episode is whole
    assert 2 <= n < 200
    rerun = collect(*args[:2], "--episodes", "1", *args[4:])
    assert rerun.returncode == 0, rerun.stderr
    assert rerun.stdout.endswith(f"dataset now holds {n + 1} episodes\n")
    assert store.indices() == list(range(n + 1))
