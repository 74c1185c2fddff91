"""scripts/train_agent.py: the online loop end to end on short episodes, its curve, and resume after a kill."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import HANG_S, ROOT, fingerprint, one_line_error, run_script, wait_until

from data.store import EpisodeStore

ARGS = ["--task", "cartpole-swingup", "--episode-steps", 160, "--seed-episodes", 2, "--updates-per-episode", 8,
        "--eval-every", 480, "--preset", "tiny", "--rerun", "off", "--threads", 1]


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One uninterrupted 800-env-step run by the script, the reference the resumed runs must equal (read only:
    a test that writes to it works on a copy)."""
    out = tmp_path_factory.mktemp("agent") / "whole"
    r = run_script("train_agent", *ARGS, "--env-steps", 800, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def curve(out: Path) -> list[dict[str, str]]:
    with open(out / "curve.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_online_loop_end_to_end(whole: Path, tmp_path: Path) -> None:
    out = tmp_path / "agent"
    shutil.copytree(whole, out)
    rows = curve(out)
    assert [int(x["env_steps"]) for x in rows] == [160, 320, 480, 640, 800]
    assert [int(x["episodes"]) for x in rows] == [1, 2, 3, 4, 5]
    assert [x["eval_return"] != "" for x in rows] == [False, False, True, False, True]  # at 480 and at the end
    assert all(x["loss"] == "" for x in rows[:2]) and all(x["loss"] != "" for x in rows[2:])
    assert list(rows[0]) == ["env_steps", "episodes", "train_return", "eval_return", "loss",
                             "val_reward_mse_openloop", "wall_s"]
    assert (out / "curve.png").stat().st_size > 1000 and (out / "latest.pt").exists()
    assert EpisodeStore.open(out / "data").num_episodes == 5
    # Without --resume the run is not overwritten; with it and nothing left to do, it just reports.
    assert "already holds a run" in one_line_error(run_script("train_agent", *ARGS, "--env-steps", 800, "--out", out),
                                                   2, "train_agent")
    again = run_script("train_agent", *ARGS, "--env-steps", 800, "--out", out, "--resume")
    assert again.returncode == 0 and len(curve(out)) == 5


def test_resume_after_kill_matches_uninterrupted(whole: Path, tmp_path: Path) -> None:
    """SIGKILL mid-run, resume: the dataset and curve equal an uninterrupted run's (same seed)."""
    out = tmp_path / "killed"
    cmd = [sys.executable, str(ROOT / "scripts" / "train_agent.py"), *map(str, ARGS), "--env-steps", "800",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:  # the event: the first checkpoint, after the first updates and before the last episode
        wait_until(lambda: (out / "latest.pt").exists(), "the first checkpoint", proc,
                   progress=lambda: fingerprint(out))
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    partial = EpisodeStore.open(out / "data").num_episodes
    assert partial < 5
    r = run_script("train_agent", *ARGS, "--env-steps", 800, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = EpisodeStore.open(whole / "data"), EpisodeStore.open(out / "data")
    assert a.indices() == b.indices()
    for i in a.indices():
        ea, eb = a.load(i), b.load(i)
        assert all((ea[k] == eb[k]).all() for k in ea), f"episode {i} differs after resume"
    strip = [{k: v for k, v in row.items() if k != "wall_s"} for row in curve(whole)]
    assert strip == [{k: v for k, v in row.items() if k != "wall_s"} for row in curve(out)]


def test_sigint_exits_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "agent"
    cmd = [sys.executable, str(ROOT / "scripts" / "train_agent.py"), *map(str, ARGS), "--env-steps", "8000",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: (out / "latest.pt").exists(), "the first checkpoint", proc,
                   progress=lambda: fingerprint(out))
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=HANG_S)  # a hang guard: that it stops is the question, not how fast
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    n = EpisodeStore.open(out / "data").num_episodes
    assert run_script("train_agent", *ARGS, "--env-steps", 960, "--out", out, "--resume").returncode == 0
    assert EpisodeStore.open(out / "data").num_episodes == 6 >= n


def test_the_online_loop_runs_in_process_and_continues_a_shorter_run_exactly(whole: Path, tmp_path: Path) -> None:
    """The loop as a library call (world_model.jobs.train_agent.main, what a sweep runs in process): 480 env
    steps then --resume to 800 gives the curve and dataset of the script's uninterrupted 800-step run."""
    import torch

    from world_model.jobs.train_agent import main

    threads = torch.get_num_threads()
    try:
        args = [str(a) for a in ARGS]
        assert main([*args, "--env-steps", "480", "--out", str(tmp_path / "part")]) == 0
        assert main([*args, "--env-steps", "800", "--out", str(tmp_path / "part"), "--resume"]) == 0
    finally:
        torch.set_num_threads(threads)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(curve(tmp_path / "part")) == strip(curve(whole))
    a, b = EpisodeStore.open(whole / "data"), EpisodeStore.open(tmp_path / "part" / "data")
    assert a.indices() == b.indices()
    for i in a.indices():
        assert all((a.load(i)[k] == b.load(i)[k]).all() for k in a.load(i))


def test_the_six_task_summary_ships_seed_0s_weights_and_names_the_grid_flags(whole: Path, tmp_path: Path) -> None:
    """benchmarks/six-tasks/summarize_six.py over a grid folder holding one finished run (made outside a sweep,
    so without attempt.json): its curve is collected, its weights shipped (plannable by run-mpc) where --models
    says, the training and evaluation flags named, and the runs that are not there listed as remaining."""
    import json

    runs, out = tmp_path / "runs", tmp_path / "six"
    shutil.copytree(whole, runs / "train" / "cartpole-swingup" / "cem" / "s0")
    flags = ["--env-steps", "800", "--preset", "tiny", "--rerun", "off"]
    (runs / "train" / "sweep.json").write_text(json.dumps({"job": "train-agent", "flags": flags}))
    eval_flags = ["--model", f"{runs}/train/{{task}}/cem/s{{seed}}", "--preset", "tiny", "--episodes", "10",
                  "--horizon", "4", "--video", f"{runs}/eval/{{task}}/cem/s{{seed}}/video.gif"]
    (runs / "eval").mkdir()
    (runs / "eval" / "sweep.json").write_text(json.dumps({"job": "run-mpc", "flags": eval_flags}))
    tool = ROOT / "benchmarks" / "six-tasks" / "summarize_six.py"
    models = tmp_path / "models"
    r = subprocess.run([sys.executable, str(tool), "--runs", str(runs), "--out", str(out), "--models", str(models)],
                       capture_output=True, text=True, timeout=HANG_S, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    shipped = models / "cartpole-swingup" / "latest.pt"
    assert not (out / "models").exists()
    assert 0 < shipped.stat().st_size < (whole / "latest.pt").stat().st_size, "weights only, no optimizer state"
    assert (out / "runs" / "cartpole-swingup" / "s0" / "curve.csv").read_bytes() == (whole / "curve.csv").read_bytes()
    readme = (out / "README.md").read_text()
    assert "train_agent.py --env-steps 800 --preset tiny --rerun off" in readme, readme
    assert "`run_mpc.py --preset tiny --episodes 10 --horizon 4` on its final model" in readme, readme
    assert "| walker-walk | 2 | remaining (0) |" in readme, readme
    assert "## Cost" in readme and "| cartpole-swingup | 0 | " in readme.split("## Cost")[1], readme  # its profile
    assert (out / "runs" / "cartpole-swingup" / "s0" / "profile.json").is_file()
    summary = json.loads((out / "summary.json").read_text())
    row = next(x for x in summary["rows"] if x["task"] == "cartpole-swingup")
    assert row["seeds_trained"] == 1 and row["eval_100k"] == float(curve(whole)[-1]["eval_return"]), row
    plan = run_script("run_mpc", "--model", shipped.parent, "--preset", "tiny", "--episodes", 1, "--episode-steps", 16,
                      "--rerun", "off", "--out", tmp_path / "eval")  # fmt: skip
    assert plan.returncode == 0, plan.stderr[-2000:]
    # A new machine's RUNS lacks the run: the summary still counts it from OUT's committed outputs and keeps the
    # grid's flags, and the shipped weights stay as they are.
    before = shipped.read_bytes()
    r = subprocess.run([sys.executable, str(tool), "--runs", str(tmp_path / "new-runs"), "--out", str(out),
                        "--models", str(models)], capture_output=True, text=True, timeout=HANG_S, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    again = json.loads((out / "summary.json").read_text())
    assert again["rows"] == summary["rows"] and again["train_flags"] == flags, again
    assert again["eval_flags"] == eval_flags, again
    assert "| cartpole-swingup | 0 | done (800) |" in (out / "README.md").read_text()
    assert shipped.read_bytes() == before
    assert "| cartpole-swingup | 528 | 839.4 |" in (out / "summary.md").read_text()
    # Issue 36's further tasks, one seed: TD-MPC2's and DreamerV3's figures beside them, nothing run yet.
    r = subprocess.run([sys.executable, str(tool), "--runs", str(tmp_path / "new-runs"), "--out",
                        str(tmp_path / "six2"), "--tasks", "walker-run", "hopper-stand", "--seeds", "0"],
                       capture_output=True, text=True, timeout=HANG_S, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    further = json.loads((tmp_path / "six2" / "summary.json").read_text())
    assert [(x["task"], x["dreamerv3"], x["tdmpc2"], x["seeds_trained"]) for x in further["rows"]] == [
        ("walker-run", 243.2, 723.0, 0), ("hopper-stand", 58.7, 28.2, 0)], further["rows"]
    assert "| hopper-stand | 0 | remaining (0) |" in (tmp_path / "six2" / "README.md").read_text()


def test_the_planning_budget_overrides_the_presets_and_stays_with_the_run(whole: Path, tmp_path: Path) -> None:
    """--horizon H --population N --elites K plan with that budget instead of the preset's (tiny: H=6, N=20,
    K=4, I=2), so the planned episodes differ from the same run at the preset's; the checkpoint keeps the
    budget and the optimizer, and a resume with another horizon, population or optimizer is refused."""
    import torch

    out = tmp_path / "h3"
    r = run_script("train_agent", *ARGS, "--env-steps", 800, "--horizon", 3, "--population", 12, "--elites", 3,
                   "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    extra = torch.load(out / "latest.pt", weights_only=False)["extra"]
    assert extra["horizon"] == 3 and extra["plan_options"] == {"population": 12, "elites": 3, "iterations": 2}, extra
    theirs_extra = torch.load(whole / "latest.pt", weights_only=False)["extra"]
    assert theirs_extra["horizon"] == 6 and theirs_extra["plan_options"]["population"] == 20, theirs_extra
    seeded, planned = slice(0, 2), slice(2, None)  # 2 random seed episodes, then planning
    ours, theirs = curve(out), curve(whole)
    assert [x["train_return"] for x in ours[seeded]] == [x["train_return"] for x in theirs[seeded]]
    assert [x["train_return"] for x in ours[planned]] != [x["train_return"] for x in theirs[planned]]
    for flag, value, saved in (("--horizon", 4, 3), ("--population", 16, 12), ("--optimizer", "random", "cem")):
        err = one_line_error(run_script("train_agent", *ARGS, "--env-steps", 960, flag, value, "--out", out,
                                        "--resume"), 2, "train_agent")  # fmt: skip
        assert f"{flag} {value} differs from the run" in err and f"({saved})" in err, err
    again = run_script("train_agent", *ARGS, "--env-steps", 960, "--population", 12, "--out", out, "--resume")
    assert again.returncode == 0, again.stderr[-2000:]
    extra = torch.load(out / "latest.pt", weights_only=False)["extra"]
    assert extra["horizon"] == 3 and extra["plan_options"]["population"] == 12, extra
    assert extra["optimizer"] == "cem", extra


def test_a_trained_model_plans_with_its_loops_budget_unless_told_otherwise(tmp_path: Path) -> None:
    """run_mpc on a train_agent run, or on its weights-only copy, defaults to the budget the loop planned with
    (its horizon, population, elites) when the preset and optimizer are the run's; a flag or another preset wins."""
    import json

    from world_model.learned.checkpoint import export_weights

    run = tmp_path / "run"
    r = run_script("train_agent", *ARGS, "--env-steps", 480, "--horizon", 3, "--population", 12, "--elites", 3,
                   "--out", run)
    assert r.returncode == 0, r.stderr[-2000:]
    shipped = export_weights(run, tmp_path / "shipped").parent

    def settings(model: Path, name: str, *flags: object) -> dict:
        res = run_script("run_mpc", "--model", model, "--episodes", 1, "--episode-steps", 48, "--rerun", "off",
                         "--threads", 1, *flags, "--out", tmp_path / name)
        assert res.returncode == 0, res.stderr[-2000:]
        return json.loads((tmp_path / name / "results.json").read_text())["settings"]

    for model, name in ((run, "run"), (shipped, "shipped")):
        s = settings(model, f"{name}-own", "--preset", "tiny")
        assert (s["budget"], s["horizon"], s["population"], s["elites"], s["iterations"]) == (
            "the model's loop", 3, 12, 3, 2), s
    for model, name in ((run, "run"), (shipped, "shipped")):  # no planner flag at all: the loop's preset too
        s = settings(model, f"{name}-default")
        assert (s["preset"], s["budget"], s["horizon"], s["population"]) == ("tiny", "the model's loop", 3, 12), s
    s = settings(shipped, "flag", "--preset", "tiny", "--horizon", 5, "--population", 8)
    assert (s["horizon"], s["population"], s["elites"]) == (5, 8, 3), s
    s = settings(shipped, "other-preset", "--preset", "cpu")
    assert (s["budget"], s["horizon"], s["population"]) == ("the preset", 12, 100), s


def test_the_default_preset_is_attempt_4s_recipe_and_a_resumed_run_keeps_its_own(whole: Path, tmp_path: Path) -> None:
    """cpu-value (the loop's default) is cpu with attempt 4's flags and the fused update, and nothing else changed;
    --compile on takes the fused loop away from it; --resume without
    --preset continues a run at the preset it began with (here tiny), not at the new default."""
    import dataclasses

    import torch

    from world_model.cli import train_config_from_args
    from world_model.jobs.train_agent import parse_args, run_preset
    from world_model.presets import DEFAULT_PRESET, PRESETS

    cpu, new = PRESETS["cpu"], PRESETS[DEFAULT_PRESET]
    assert DEFAULT_PRESET == "cpu-value"
    assert new.planner == dataclasses.replace(cpu.planner, horizon=4)
    assert new.model == dataclasses.replace(cpu.model, value=True)
    assert new.train == dataclasses.replace(cpu.train, free_nats_mode="mean", value_expectile=0.7, fused=True)
    fresh = ["--task", "cartpole-swingup", "--env-steps", "800"]
    assert run_preset(parse_args([*fresh, "--out", str(tmp_path / "new")])) == "cpu-value"
    assert run_preset(parse_args([*fresh, "--out", str(tmp_path / "new"), "--resume"])) == "cpu-value"
    compiled = train_config_from_args(parse_args([*fresh, "--compile", "on", "--out", str(tmp_path / "c")]), new.train)
    assert compiled.compile and not compiled.fused
    out = tmp_path / "agent"
    shutil.copytree(whole, out)
    args = [str(a) for a in ARGS]
    no_preset = [a for i, a in enumerate(args) if a != "--preset" and (i == 0 or args[i - 1] != "--preset")]
    assert run_preset(parse_args([*no_preset, "--env-steps", "960", "--out", str(out), "--resume"])) == "tiny"
    assert run_script("train_agent", *no_preset, "--env-steps", 960, "--out", out, "--resume").returncode == 0
    assert len(curve(out)) == 6
    assert torch.load(out / "latest.pt", weights_only=True)["extra"]["preset"] == "tiny"
