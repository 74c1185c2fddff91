"""scripts/train_model.py end to end: bad input, resume equals an uninterrupted run, SIGINT, refusals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import HANG_S, fingerprint, wait_until
from warm_python import run_python

from data.collect import episode_seeds, random_policy, run_episode
from data.envs import make_env
from data.store import DatasetMeta, EpisodeStore

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "train_model.py"
TINY = ["--preset", "tiny", "--threads", "1", "--val-fraction", "0.25", "--val-batches", "1"]


def collect(root: Path, task: str, episodes: int, env_steps: int = 200) -> Path:
    env = make_env(task, episode_steps=env_steps)
    store = EpisodeStore.create_or_open(root, DatasetMeta.from_env(env))
    for i in range(episodes):
        init_seed, policy_seed = episode_seeds(0, i)
        store.append(run_episode(env, random_policy(env, policy_seed), seed=init_seed))
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return collect(tmp_path_factory.mktemp("cartpole"), "cartpole-swingup", 4)


def run(*args: object, timeout: float = HANG_S) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return run_python([SCRIPT, *args], timeout=timeout, env=env, cwd=ROOT)


def metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def weights(out: Path) -> dict:
    return torch.load(out / "latest.pt", weights_only=True)


def error_line(proc: subprocess.CompletedProcess) -> str:
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_bad_data_is_refused_with_one_line(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "meta.json").write_text("{not json")
    cases = {tmp_path / "missing": "does not exist", empty: "empty folder", a_file: "is a file", broken: "meta.json"}
    for path, message in cases.items():
        proc = run("--data", path, "--out", tmp_path / "out", "--steps", 5)
        assert proc.returncode == 2, (path, proc.stderr)
        assert message in error_line(proc) and str(path) in proc.stderr
    proc = run("--data", empty, "--out", tmp_path / "out", "--steps", 0)
    assert proc.returncode == 2 and "--steps" in error_line(proc)


def test_resume_equals_uninterrupted_run(data: Path, tmp_path: Path) -> None:
    common = ["--data", data, "--eval-every", 2, "--checkpoint-every", 4, *TINY]
    full, split = tmp_path / "full", tmp_path / "split"
    assert run(*common, "--out", full, "--steps", 10).returncode == 0
    first = run(*common, "--out", split, "--steps", 6)  # stops mid-block: the resume must fast-forward the sampler
    assert first.returncode == 0, first.stderr
    assert weights(split)["step"] == 6
    with open(split / "metrics.jsonl", "a") as f:  # as if killed after logging step 8 but before checkpointing
        f.write(json.dumps({"step": 8, "loss": 0.0}) + "\n")
    refused = run(*common, "--out", split, "--steps", 10)
    assert refused.returncode == 2 and "--resume" in error_line(refused)
    resumed = run(*common, "--out", split, "--steps", 10, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    a, b = weights(full), weights(split)
    assert a["step"] == b["step"] == 10
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k  # bit-identical
    for k, v in a["optimizer"]["state"].items():
        assert all(torch.equal(v[s], b["optimizer"]["state"][k][s]) for s in v)
    assert metrics(full) == metrics(split)
    assert [m["step"] for m in metrics(full)] == [2, 4, 6, 8, 10]
    for key in ("loss", "val_obs_mse", "val_reward_mse", "val_reward_mse_openloop", "val_reward_mse_const"):
        assert key in metrics(full)[-1]
    done = run(*common, "--out", split, "--steps", 10, "--resume")
    assert done.returncode == 0 and "nothing to do" in done.stdout


def test_sigint_saves_a_checkpoint_and_resumes(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    cmd = [sys.executable, str(SCRIPT), "--data", str(data), "--out", str(out), "--steps", "100000",
           "--eval-every", "1", "--checkpoint-every", "100000", *TINY]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        wait_until(lambda: (out / "metrics.jsonl").exists() and len(metrics(out)) >= 3, "three validations", proc,
                   progress=lambda: fingerprint(out))
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=HANG_S)  # a hang guard, not a speed limit
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    step = weights(out)["step"]
    assert step >= 3 and "--resume" in stdout
    resumed = run("--data", data, "--out", out, "--steps", step + 2, "--eval-every", 1, "--resume", *TINY)
    assert resumed.returncode == 0, resumed.stderr
    assert weights(out)["step"] == step + 2
    assert [m["step"] for m in metrics(out)] == list(range(1, step + 3))


def test_resume_with_another_task_is_refused(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert run("--data", data, "--out", out, "--steps", 2, *TINY).returncode == 0
    other = collect(tmp_path / "balance", "cartpole-balance", 2)
    proc = run("--data", other, "--out", out, "--steps", 4, "--resume", *TINY)
    assert proc.returncode == 2
    line = error_line(proc)
    assert "cartpole-swingup" in line and "cartpole-balance" in line
    proc = run("--data", data, "--out", out, "--steps", 4, "--resume", "--preset", "cpu")
    assert proc.returncode == 2 and "--preset" in error_line(proc)


def test_training_flags_override_the_preset_and_must_match_on_resume(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    flags = ["--free-nats", "0.5", "--kl-balance", "0.8", "--batch", "4", "--length", "16"]
    r = run("--data", data, "--out", out, "--steps", 2, *TINY, "--rerun", "off", *flags)
    assert r.returncode == 0, r.stderr[-2000:]
    saved = weights(out)["train_config"]
    assert (saved["free_nats"], saved["kl_balance"], saved["batch"], saved["length"]) == (0.5, 0.8, 4, 16)
    r = run("--data", data, "--out", out, "--steps", 3, "--resume", "--rerun", "off", "--free-nats", "0.5")
    assert r.returncode == 0, r.stderr[-2000:]  # the same value is accepted
    r = run("--data", data, "--out", out, "--steps", 4, "--resume", "--rerun", "off", "--kl-balance", "0.5")
    assert r.returncode == 2
    expected = f"train_model.py: error: --kl-balance 0.5 differs from the run in {out} (0.8); drop it to resume"
    assert error_line(r) == expected
