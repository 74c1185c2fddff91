"""The online loop as a library object (world_model.online) trains exactly as the job did before it moved there.

The same train_agent flags at the `cpu` preset, run by this checkout and by commit f617124's (the last one with
the loop inside the job's ``main``, unpacked with ``git archive``), side by side on this CPU: the datasets, the
curve (all but its wall-clock column) and every field of the checkpoint (weights, Adam, RNG states, the extra
the planner reads) must be identical.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import HANG_S, ROOT
from test_determinism import episodes, same_episodes, same_tensors

from world_model.learned.rssm import RSSMConfig
from world_model.learned.training import TrainConfig

BEFORE = "f617124"
CONFIGS = {"model_config": RSSMConfig, "train_config": TrainConfig}
# The cpu preset's model and training; a smaller planning budget than its own (the same code plans either way).
FLAGS = ["--task", "cartpole-swingup", "--preset", "cpu", "--episode-steps", "256", "--seed-episodes", "2",
         "--updates-per-episode", "5", "--eval-every", "512", "--env-steps", "1280", "--threads", "1",
         "--population", "40", "--elites", "4", "--iterations", "2", "--rerun", "off"]  # fmt: skip


def old_tree(dest: Path) -> Path:
    """Commit BEFORE's files under ``dest`` (skips where the checkout has no history: a tarball, a shallow clone)."""
    have = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{BEFORE}^{{commit}}"], capture_output=True)
    if have.returncode != 0:
        pytest.skip(f"commit {BEFORE} is not in this checkout's history (a shallow clone or no git)")
    dest.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", BEFORE], capture_output=True, check=True,
                             timeout=HANG_S)  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True, timeout=HANG_S)
    return dest


def curve(out: Path) -> list[dict[str, str]]:
    with open(out / "curve.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


def test_the_loop_object_trains_bit_for_bit_as_the_job_before_it(tmp_path: Path) -> None:
    old = old_tree(tmp_path / "old")
    # The old tree's packages first on the path: its scripts import its own world_model, planner and data.
    env_old = {**os.environ, "PYTHONPATH": str(old)}
    procs = [
        subprocess.Popen([sys.executable, str(old / "scripts" / "train_agent.py"), *FLAGS, "--out",
                          str(tmp_path / "a")], cwd=old, env=env_old, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True),
        subprocess.Popen([sys.executable, str(ROOT / "scripts" / "train_agent.py"), *FLAGS, "--out",
                          str(tmp_path / "b")], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True),
    ]  # fmt: skip
    errors = [p.communicate(timeout=HANG_S)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errors
    a, b = tmp_path / "a", tmp_path / "b"
    assert same_episodes(episodes(a / "data"), episodes(b / "data"))
    rows = curve(a)
    assert len(rows) == 5 and rows[-1]["eval_return"] != "", rows  # a planned, evaluated run: not a trivial one
    assert curve(b) == rows
    old_ckpt, new_ckpt = (torch.load(x / "latest.pt", weights_only=False) for x in (a, b))
    assert list(old_ckpt) == list(new_ckpt)
    for key in old_ckpt:
        if key in CONFIGS:  # fields added since keep their defaults: the features they name are off here
            old_cfg, new_cfg = old_ckpt[key], new_ckpt[key]
            assert {k: new_cfg[k] for k in old_cfg} == old_cfg, f"checkpoint field {key!r} differs from {BEFORE}'s"
            defaults = {f.name: f.default for f in dataclasses.fields(CONFIGS[key])}
            assert {k: v for k, v in new_cfg.items() if k not in old_cfg} == {
                k: defaults[k] for k in new_cfg if k not in old_cfg}, key  # fmt: skip
            continue
        assert same_tensors(old_ckpt[key], new_ckpt[key]), f"checkpoint field {key!r} differs from {BEFORE}'s"
    assert old_ckpt["step"] == 15
