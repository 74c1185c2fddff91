"""scripts/sweep.py without Ray: the grid, its folders, skipping and resuming, a killed driver, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import HANG_S, ROOT, fingerprint, one_line_error, run_script, wait_until

from world_model import sweep
from world_model.cli import UsageError

MPC = ["--model", "sim", "--preset", "tiny", "--episodes", "1", "--episode-steps", "200", "--rerun", "off"]
AGENT = ["--episode-steps", "160", "--seed-episodes", "2", "--updates-per-episode", "8", "--eval-every", "480",
         "--preset", "tiny", "--rerun", "off"]


def test_grid_expands_with_placeholders_and_refuses_the_sweeps_own_flags(tmp_path: Path) -> None:
    runs = sweep.expand_grid("run-mpc", ["cartpole-swingup", "reacher-easy"], ["cem"], [0, 1],
                             ["--model", "models/{task}/s{seed}"], tmp_path)
    assert [r.key for r in runs] == ["cartpole-swingup/cem/s0", "cartpole-swingup/cem/s1", "reacher-easy/cem/s0",
                                     "reacher-easy/cem/s1"]
    assert runs[3].folder == str(tmp_path.absolute() / "reacher-easy" / "cem" / "s1")
    assert runs[3].argv[-2:] == ("--model", "models/reacher-easy/s1")
    for flag in ("--seed", "--out=x", "--task"):
        with pytest.raises(UsageError, match="set by the sweep"):
            sweep.expand_grid("run-mpc", ["cartpole-swingup"], ["cem"], [0], [flag, "1"], tmp_path)
    with pytest.raises(UsageError, match="placeholder"):
        sweep.expand_grid("run-mpc", ["cartpole-swingup"], ["cem"], [0], ["--model", "{nope}"], tmp_path)


def test_progress_shows_a_running_train_agent_runs_steps_and_latest_evaluation(tmp_path: Path) -> None:
    agent, mpc = (sweep.expand_grid(job, ["walker-walk"], ["cem"], [2], [], tmp_path / job)[0]
                  for job in ("train-agent", "run-mpc"))  # fmt: skip
    assert sweep.progress(agent) is None  # not started
    Path(agent.folder).mkdir(parents=True)
    curve = Path(agent.folder) / "curve.csv"
    header = "env_steps,episodes,train_return,eval_return,loss,val_reward_mse_openloop,wall_s\n"
    curve.write_text(header)
    assert sweep.progress(agent) is None  # no row yet
    curve.write_text(header + "1000,1,40.0,,,,3.0\n")
    assert sweep.progress(agent) == "walker-walk/s2 1k eval -"
    curve.write_text(header + "1000,1,40.0,,,,3.0\n42000,42,180.5,213.4,3.1,0.01,900.0\n43000,43,190.0,,3.0,0.02,990\n")
    assert sweep.progress(agent) == "walker-walk/s2 43k eval 213"
    Path(mpc.folder).mkdir(parents=True)
    (Path(mpc.folder) / "curve.csv").write_text(header + "1000,1,40.0,,,,3.0\n")
    assert sweep.progress(mpc) is None  # only train-agent runs have a curve to show


def test_grid_runs_skips_finished_runs_and_restarts_unfinished_ones(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    args = ["--job", "run-mpc", "--task", "cartpole-swingup", "--optimizer", "cem", "random", "--seed", "0",
            "--out", out, "--", *MPC]
    r = run_script("sweep", *args)
    assert r.returncode == 0, r.stderr[-2000:]
    runs = sorted(out.glob("cartpole-swingup/*/s0"))
    assert [p.parent.name for p in runs] == ["cem", "random"]
    for p in runs:
        done = json.loads((p / "complete.json").read_text())
        results = json.loads((p / "results.json").read_text())
        assert done["job"] == "run-mpc" and done["return"] == results["mean"]
        assert "--- sweep: run-mpc" in (p / "log.txt").read_text()
    assert (out / "summary" / "summary.md").exists()
    assert json.loads((out / "sweep.json").read_text())["job"] == "run-mpc"
    first = (runs[0] / "results.json").read_bytes()

    # An unfinished run (no completion mark) is set aside and run again; the finished one is skipped.
    (runs[1] / "complete.json").unlink()
    r = run_script("sweep", *args)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "cartpole-swingup/cem/s0: finished before, skipped" in r.stdout
    assert "cartpole-swingup/random/s0: return" in r.stdout and "(restarted)" in r.stdout
    assert (runs[0] / "results.json").read_bytes() == first
    aside = out / "_partial" / "cartpole-swingup" / "random" / "s0-1"
    assert (aside / "results.json").exists() and (runs[1] / "complete.json").exists()
    assert json.loads((aside / "results.json").read_text())["returns"] == \
        json.loads((runs[1] / "results.json").read_text())["returns"], "the same seed gives the same run"

    # Other flags on the same folder: refused, nothing run.
    bad = run_script("sweep", *args[:-len(MPC)], *MPC[:-2])
    assert "holds a sweep of other settings" in one_line_error(bad, 2, "sweep")


def test_a_failed_run_gets_one_line_and_the_grid_goes_on(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    # run-mpc with a model folder that holds no model: the run fails at its start, the other one runs.
    (tmp_path / "models" / "cem").mkdir(parents=True)
    r = run_script("sweep", "--job", "run-mpc", "--task", "cartpole-swingup", "--optimizer", "cem", "random",
                   "--out", out, "--", "--model", str(tmp_path / "models" / "{optimizer}"), *MPC[2:])
    assert r.returncode == 1, r.stderr[-2000:]
    failed = [x for x in r.stderr.replace("\r", "\n").splitlines() if x.startswith("FAILED")]
    assert len(failed) == 2 and "cartpole-swingup seed 0 (cem)" in failed[0] and "log: " in failed[0]
    assert "--model" in failed[0] and failed[0].endswith("log.txt)")
    assert "2 of 2 runs failed" in r.stderr


@pytest.mark.parametrize("argv, message", [
    (["--job", "train", "--task", "cartpole-swingup"], "--job: invalid choice"),
    (["--job", "run-mpc", "--task", "cartpole-swingdown", "--", "--model", "sim"], "cartpole-swingdown"),
    (["--job", "run-mpc", "--task", "cartpole-swingup", "--optimizer", "cmaez", "--", "--model", "sim"], "cmaez"),
    (["--job", "run-mpc", "--task", "cartpole-swingup", "--", "--model", "sim", "--env-steps", "5"],
     "unrecognized arguments: --env-steps"),
    (["--job", "train-agent", "--task", "cartpole-swingup", "--", "--env-steps", "5", "--seed", "3"],
     "--seed is set by the sweep"),
])
def test_bad_grids_are_refused_before_anything_starts(tmp_path: Path, argv: list[str], message: str) -> None:
    out = tmp_path / "sweep"
    i = argv.index("--") if "--" in argv else len(argv)
    line = one_line_error(run_script("sweep", *argv[:i], "--out", out, *argv[i:]), 2, "sweep")
    assert message in line, line
    assert not out.exists(), "nothing started"


def test_workers_without_ray_installed_is_one_usage_line_and_nothing_is_created(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from world_model.jobs import sweep as job

    monkeypatch.setitem(sys.modules, "ray", None)  # what a machine without the dist extra sees
    out = tmp_path / "sweep"
    with pytest.raises(UsageError, match=r"--workers 2 needs Ray.*pip install -e '\.\[dist\]'.*--workers 1"):
        job.main(["--job", "run-mpc", "--task", "cartpole-swingup", "--workers", "2", "--out", str(out),
                  "--", *MPC])
    assert not out.exists(), "nothing started"


def test_a_local_ray_that_does_not_start_is_one_line_and_nothing_is_created(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ray

    from world_model.cli import RunError
    from world_model.jobs import sweep as job

    def fail(*args: object, **kwargs: object) -> None:  # what Ray raises when its node does not come up in time
        raise Exception("The current node timed out during startup.")

    monkeypatch.setattr(ray, "init", fail)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # as in a fresh process, whatever ran before in this one
    out = tmp_path / "sweep"
    with pytest.raises(RunError, match=r"--workers 2: the local Ray instance did not start \(The current node"):
        job.main(["--job", "run-mpc", "--task", "cartpole-swingup", "--workers", "2", "--out", str(out),
                  "--", *MPC])
    assert not out.exists(), "nothing started"


def test_killed_driver_rerun_skips_finished_runs_and_resumes_the_partial_one(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "scripts" / "sweep.py"), "--job", "train-agent", "--task", "cartpole-swingup",
           "--seed", "0", "1", "--out", str(out), "--", "--env-steps", "640", *AGENT]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    second = out / "cartpole-swingup" / "cem" / "s1"
    try:  # the file event: seed 1's first checkpoint (seed 0 is finished by then)
        wait_until(lambda: (second / "latest.pt").exists(), "seed 1's first checkpoint", proc,
                   progress=lambda: fingerprint(out))
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    first = out / "cartpole-swingup" / "cem" / "s0"
    assert (first / "complete.json").exists() and not (second / "complete.json").exists()
    mark = (first / "complete.json").read_bytes()
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "cartpole-swingup/cem/s0: finished before, skipped" in r.stdout
    assert "cartpole-swingup/cem/s1: return" in r.stdout and "(resumed)" in r.stdout
    assert (first / "complete.json").read_bytes() == mark
    attempt = json.loads((second / "attempt.json").read_text())
    assert attempt["attempt"] == 2 and attempt["resumed"] is True
    rows = (second / "curve.csv").read_text().splitlines()[1:]
    assert [int(x.split(",")[0]) for x in rows] == [160, 320, 480, 640], "nothing duplicated, nothing lost"
    assert (out / "summary" / "summary.md").exists()
