"""scripts/run_mpc.py end to end: the simulator and a tiny trained model, results.json, refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import HANG_S, one_line_error, run_script

KEYS = {"task", "optimizer", "settings", "model", "seed", "returns", "mean", "stderr", "env_steps", "decisions",
        "ms_per_decision", "fallbacks"}


def test_sim_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--optimizer", "cem", "--preset",
                   "tiny", "--episodes", 3, "--episode-steps", 48, "--rerun", "off", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= KEYS
    assert res["task"] == "cartpole-swingup" and res["model"] == "sim" and res["optimizer"] == "cem"
    assert len(res["returns"]) == 3 and res["decisions"] == 3 * 6 and res["env_steps"] == 3 * 48
    assert res["fallbacks"] == [0, 0, 0]
    m = len(res["returns"])
    mean = sum(res["returns"]) / m
    sd = math.sqrt(sum((x - mean) ** 2 for x in res["returns"]) / (m - 1))
    assert res["mean"] == pytest.approx(mean) and res["stderr"] == pytest.approx(sd / math.sqrt(m))
    s = res["settings"]
    assert (s["horizon"], s["population"], s["elites"], s["iterations"]) == (6, 20, 4, 2)
    assert "return" in r.stdout and str(out / "results.json") in r.stdout
    # The same run again refuses to overwrite it.
    again = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--preset", "tiny",
                       "--episodes", 1, "--episode-steps", 16, "--rerun", "off", "--out", out)
    assert "already holds a run" in one_line_error(again, 2, "run_mpc")


def test_threads_reach_the_simulators_rollouts(tmp_path: Path) -> None:
    for threads, expected in ((["--threads", "1"], 1), ([], 2)):
        out = tmp_path / f"run{len(threads)}"
        r = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--preset", "tiny", "--episodes", 1,
                       "--episode-steps", 16, "--rerun", "off", "--out", out, *threads)
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads((out / "results.json").read_text())["rollout_threads"] == expected


def test_sim_plans_better_than_random(tmp_path: Path) -> None:
    """Planning through the true simulator swings the pole far beyond random actions (~0-20 in 200 steps)."""
    out = tmp_path / "run"
    r = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--preset", "cpu", "--population",
                   50, "--elites", 5, "--episodes", 1, "--episode-steps", 200, "--rerun", "off", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "results.json").read_text())["mean"] > 60


def test_trained_model_end_to_end(tiny_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = run_script("run_mpc", "--model", tiny_model, "--optimizer", "icem", "--preset", "tiny", "--episodes", 1,
                   "--episode-steps", 40, "--rerun", "off", "--out", out, "--particles", 2)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert res["task"] == "cartpole-swingup" and res["decisions"] == 5 and res["stderr"] is None


def test_fallback_decisions_are_counted_and_recorded(tiny_model: Path, tmp_path: Path) -> None:
    """A model whose reward head went NaN: every decision falls back to the shifted previous plan, and
    results.json, the progress bar and the recording say so; the predicted reward is logged every decision."""
    import torch
    from test_recording import read

    broken = tmp_path / "nan-model"
    broken.mkdir()
    payload = torch.load(tiny_model / "latest.pt", weights_only=True)
    for key in payload["model"]:
        if key.startswith("reward_head."):
            payload["model"][key] = torch.full_like(payload["model"][key], float("nan"))
    torch.save(payload, broken / "latest.pt")
    out = tmp_path / "run"
    r = run_script("run_mpc", "--model", broken, "--preset", "tiny", "--episodes", 2, "--episode-steps", 40,
                   "--rerun", "save", "--rerun-every", 2, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "fallbacks=10" in r.stderr  # the progress bar's count (5 decisions per episode)
    res = json.loads((out / "results.json").read_text())
    assert res["decisions"] == 10 and res["fallbacks"] == [5, 5]
    found = read(out / "recording.rrd")
    assert found["/plan/fallback"]["rows"] == 10
    assert found["/imagined/executed_reward"]["rows"] == 10  # every decision, not only the heavy ones


def test_predicted_reward_is_logged_every_decision(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--preset", "tiny", "--episodes", 1,
                   "--episode-steps", 96, "--rerun", "save", "--rerun-every", 50, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    from test_recording import read

    found = read(out / "recording.rrd")
    assert found["/env/reward"]["rows"] == 12 and found["/imagined/executed_reward"]["rows"] == 12
    assert "/plan/fallback" not in found and json.loads((out / "results.json").read_text())["fallbacks"] == [0]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--optimizer", "cemm"], "unknown 'cemm'"),
        (["--optimizer", "nelder-mead", "--population", "10"], "does not use --population"),
        (["--elites", "50", "--population", "10"], "elites (50) must not exceed population (10)"),
        (["--horizon", "0"], "positive integer"),
        (["--task", "cartpole-swingupp"], "closest: cartpole-swingup"),
        (["--episodes", "-1"], "positive integer"),
        (["--model", "/nonexistent/model"], "no such folder"),
        (["--noise", "nan"], "--noise"),
    ],
)
def test_usage_errors(tmp_path: Path, args: list[str], needle: str) -> None:
    # argparse keeps the last value of a repeated flag, so ``args`` override the defaults before them.
    r = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--preset", "tiny",
                   "--episode-steps", 16, "--rerun", "off", "--out", tmp_path / "o", *args, timeout=HANG_S)
    assert needle in one_line_error(r, 2, "run_mpc")
    assert not (tmp_path / "o" / "results.json").exists()


def test_video_of_the_first_episode(tmp_path: Path) -> None:
    from PIL import Image

    gif = tmp_path / "videos" / "cartpole.gif"
    r = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--preset", "tiny", "--episodes", 2,
                   "--episode-steps", 160, "--rerun", "off", "--out", tmp_path / "run", "--video", gif,
                   "--video-size", 48)
    assert r.returncode == 0, r.stderr[-2000:]
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.size == (48, 48) and im.n_frames == 21, "the reset frame + 20 decisions"
    video = json.loads((tmp_path / "run" / "results.json").read_text())["video"]
    assert video["frames"] == 21 and video["bytes"] == gif.stat().st_size and video["fps"] == pytest.approx(12.5)
    bad = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--video", tmp_path / "v.mp4",
                     "--out", tmp_path / "bad")
    assert "expected a .gif path" in one_line_error(bad, 2, "run_mpc") and not (tmp_path / "bad").exists()


def test_videos_are_thinned_to_fit(tmp_path: Path) -> None:
    import numpy as np

    from world_model.video import encode_gif, write_gif

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(40)]
    full = len(encode_gif(frames, 10.0))
    info = write_gif(tmp_path / "v.gif", frames, 10.0, max_bytes=full // 3)
    assert info["stride"] >= 4 and info["bytes"] <= full // 3 and info["fps"] == 10.0 / info["stride"]
    assert info["frames"] == len(frames[:: info["stride"]])


def test_weights_only_copy_plans_like_the_full_checkpoint(tiny_model: Path, tmp_path: Path) -> None:
    import torch

    from world_model.learned.checkpoint import export_weights

    slim = export_weights(tiny_model, tmp_path / "slim")
    payload = torch.load(slim, weights_only=True)
    assert payload["optimizer"] is None and payload["rng"] is None and set(payload["extra"]) <= {
        "preset", "seed", "exported_from_step"}
    assert slim.stat().st_size < (tiny_model / "latest.pt").stat().st_size
    args = ["--preset", "tiny", "--episodes", 1, "--episode-steps", 80, "--rerun", "off"]
    full = run_script("run_mpc", "--model", tiny_model, *args, "--out", tmp_path / "full")
    copy = run_script("run_mpc", "--model", tmp_path / "slim", *args, "--out", tmp_path / "copy")
    assert full.returncode == 0 and copy.returncode == 0, (full.stderr[-1500:], copy.stderr[-1500:])
    returns = [json.loads((tmp_path / d / "results.json").read_text())["returns"] for d in ("full", "copy")]
    assert returns[0] == returns[1]
