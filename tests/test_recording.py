"""world_model/recording.py and scripts/view_run.py: what a run records, read back from the .rrd.

A synthetic run plans with the real ``planner.optimize`` against a tiny tracking evaluator and logs
through the recorder's API the way the scripts do; the file is then read back with
``rerun.chunk.RrdReader`` and its entities, timelines and row counts compared with what was logged.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import HANG_S, ROOT, one_line_error, run_script

import planner
from planner.protocols import Rollout
from world_model import recording as R
from world_model.cli import ArgumentParser, UsageError

H, A, REPEAT = 6, 2, 4
ORANGE = (200, 80, 40)


class Track:
    """Reward per step ``exp(-|a_h - target_h|²)``; pixel 'observations' are the reward as a grey frame."""

    shape = (H, A)

    def __init__(self, phase: float) -> None:
        self.target = torch.sin(torch.linspace(0, 2, H)[:, None] + phase + torch.arange(A)).float()

    def _rewards(self, c: torch.Tensor) -> torch.Tensor:
        return torch.exp(-((c - self.target) ** 2).sum(-1))

    def evaluate(self, c: torch.Tensor) -> torch.Tensor:
        return self._rewards(c).sum(-1)

    def rollout(self, c: torch.Tensor) -> Rollout:
        r = self._rewards(c)
        frames = (r[..., None, None, None] * 255).to(torch.uint8).expand(*r.shape, 3, 12, 12)  # [N, H, 3, h, w]
        return Rollout(returns=r.sum(-1), rewards=r, states=frames)


def synthetic_run(out: Path, decisions: int = 7, iterations: int = 3, every: int = 3, top: int = 5,
                  optimizer: str = "cem", budget: float | None = None, **options: int) -> dict[str, int]:
    """Plan ``decisions`` times and log everything a run-mpc would; returns what was done."""
    rec = R.open_recording("save", out, "test-run", "mpc", every=every, top=top, budget=budget)
    opt = planner.make_optimizer(optimizer, shape=(H, A), seed=0, **options)
    rendered, episode_return, heavy = 0, 0.0, []

    def render() -> np.ndarray:
        nonlocal rendered
        rendered += 1
        frame = np.zeros((64, 64, 3), np.uint8)
        frame[:, :40] = ORANGE
        return frame

    for d in range(decisions):
        evaluator = Track(0.3 * d)
        result = planner.optimize(opt, evaluator, iterations, callback=rec.plan_callback(d, d * REPEAT, elites=4))
        if rec.heavy(d):
            heavy.append(d)
        top_candidates = rec.top_candidates()
        assert (top_candidates is None) == (not rec.heavy(d))
        executed = evaluator.rollout(result.solution[None])
        if d % 2:  # both ways: a precomputed Rollout (None is ignored) and the evaluator's rollout method
            rollout = evaluator.rollout(top_candidates) if top_candidates is not None else None
            rec.log_imagined(d, d * REPEAT, rollout, executed=executed)
        else:
            rec.log_imagined(d, d * REPEAT, evaluator.rollout, plan=result.solution)
        rec.log_predicted(d, d * REPEAT, float(executed.rewards[0, 0]))
        reward = float(executed.rewards[0, 0]) * 0.9
        episode_return += reward
        rec.log_env(d, d * REPEAT, action=result.solution[0], reward=reward, episode_return=episode_return,
                    frame=render)
        opt.shift(1)
    rec.close()
    assert rec.path == out / "recording.rrd"
    if budget is None:
        assert heavy == list(range(0, decisions, every))
    return {"decisions": decisions, "iterations": iterations, "heavy": len(heavy), "rendered": rendered}


def read(path: Path) -> dict[str, dict]:
    """Per entity: temporal ``rows``, ``static`` rows, ``timelines`` and the (static) record batches."""
    from rerun.chunk import RrdReader

    found: dict[str, dict] = defaultdict(lambda: {"rows": 0, "static": 0, "timelines": set(), "batches": [],
                                                  "static_batches": []})
    for chunk in RrdReader(path).store().stream().to_chunks():
        e = found[chunk.entity_path]
        if chunk.is_static:
            e["static"] += chunk.num_rows
            e["static_batches"].append(chunk.to_record_batch())
        else:
            e["rows"] += chunk.num_rows
            e["timelines"] |= set(chunk.timeline_names)
            e["batches"].append(chunk.to_record_batch())
    return dict(found)


def column(entity: dict, name: str) -> list:
    return [v for b in entity["batches"] for v in b.column(name).to_pylist()]


@pytest.fixture(scope="module")
def cem_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int], dict[str, dict]]:
    out = tmp_path_factory.mktemp("cem")
    done = synthetic_run(out, population=20, elites=4)
    return out / "recording.rrd", done, read(out / "recording.rrd")


def test_entities_timelines_and_rows(cem_run: tuple[Path, dict[str, int], dict[str, dict]]) -> None:
    _, done, found = cem_run
    d, i, heavy = done["decisions"], done["iterations"], done["heavy"]
    expected = {
        # every iteration
        "/plan/returns": d * i, "/plan/first": d * i,
        # every decision
        "/env/action": d, "/env/reward": d, "/env/return": d, "/imagined/executed_reward": d,
        # heavy iterations / decisions only
        "/plan/candidates": heavy * i, "/plan/horizon/mean": heavy * i,
        "/plan/horizon/mean_band": heavy * i, "/env/camera": heavy, "/imagined/rewards": heavy,
        "/imagined/rewards/executed": heavy, "/imagined/frames": heavy,
    }  # fmt: skip
    for entity, rows in expected.items():
        assert entity in found, (entity, sorted(found))
        assert found[entity]["rows"] == rows, (entity, found[entity]["rows"], rows)
    assert done["rendered"] == heavy, "frames are rendered only on heavy decisions"
    planning = {"decision", "env_step", "plan_iter"}
    for entity in expected:
        assert planning <= found[entity]["timelines"], (entity, found[entity]["timelines"])
    # Series are styled once, statically; the horizon plot's frame is static.
    for entity in ("/plan/returns", "/env/action", "/env/reward", "/imagined/executed_reward"):
        assert found[entity]["static"] == 1, entity
    assert found["/plan/horizon/frame"]["static"] == 1 and found["/plan/horizon/frame"]["rows"] == 0


def test_timeline_values(cem_run: tuple[Path, dict[str, int], dict[str, dict]]) -> None:
    _, done, found = cem_run
    d, i, every = done["decisions"], done["iterations"], 3
    plan = found["/plan/returns"]
    assert sorted(column(plan, "plan_iter")) == list(range(d * i)), "plan_iter counts across decisions"
    assert sorted(column(plan, "decision")) == [k for k in range(d) for _ in range(i)]
    assert sorted(column(plan, "env_step")) == [k * REPEAT for k in range(d) for _ in range(i)]
    env = found["/env/reward"]
    assert sorted(column(env, "env_step")) == [k * REPEAT for k in range(d)]
    # Env data carries the last plan iteration of its decision, so plan_iter views show it too.
    assert sorted(column(env, "plan_iter")) == [k * i + i - 1 for k in range(d)]
    assert sorted(column(found["/env/camera"], "decision")) == list(range(0, d, every))
    # The first action is A-dimensional; imagined strips are the `top` best candidates, H points each.
    assert all(len(v) == 2 * A for v in column(found["/plan/first"], "Scalars:scalars")), "mean and std per dim"
    strips = column(found["/imagined/rewards"], "LineStrips2D:strips")
    assert all(len(s) == 5 and all(len(line) == H for line in s) for s in strips)
    bands = column(found["/plan/horizon/mean_band"], "LineStrips2D:strips")
    assert all(len(s) == 2 * A for s in bands), "mean ± std: two strips per action dimension"
    returns = column(plan, "Scalars:scalars")
    assert all(best >= elite >= worst_elite >= mean for best, elite, worst_elite, mean in returns)


def test_budget_skips_heavy_decisions_when_logging_is_dear(tmp_path: Path) -> None:
    """A toy evaluator plans in microseconds, so any budget is overspent after decision 0."""
    done = synthetic_run(tmp_path, decisions=6, iterations=2, every=1, budget=1e-6, population=8, elites=2)
    assert done["heavy"] == 1 and done["rendered"] == 1
    found = read(tmp_path / "recording.rrd")
    assert found["/env/camera"]["rows"] == 1 and found["/plan/candidates"]["rows"] == 2
    assert found["/plan/returns"]["rows"] == 12, "scalars are never skipped"


def test_rrd_verify_passes(cem_run: tuple[Path, dict[str, int], dict[str, dict]]) -> None:
    path = cem_run[0]
    done = subprocess.run([R.viewer_binary(), "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]


def test_population_state_and_policies(tmp_path: Path) -> None:
    """GA keeps a population [P, H, A], CMA-ES-like states mix vectors and scalars; policies are flat."""
    synthetic_run(tmp_path / "ga", decisions=2, iterations=2, every=1, optimizer="ga", population=16, elites=4)
    found = read(tmp_path / "ga" / "recording.rrd")
    assert found["/plan/first"]["rows"] == 4
    names = [n for b in found["/plan/first"]["static_batches"] for row in b.column("SeriesLines:names").to_pylist()
             for n in row]
    assert names == [f"population_{s} a{j}" for s in ("mean", "std") for j in range(A)], names
    assert found["/plan/horizon/population_mean_band"]["rows"] == 4
    rec = R.open_recording("save", tmp_path / "policy", "test-policy", "train", every=1)
    opt = planner.make_optimizer("cem", shape=(3,), seed=0, population=10, elites=3)
    planner.optimize(opt, lambda c: -(c**2).sum(-1), 4, callback=rec.plan_callback(0, 0))
    rec._on_iteration(1, 1, True, None, torch.zeros(4, 3), torch.arange(4.0),
                      {"mean": torch.ones(3), "sigma": torch.tensor(0.5), "C": torch.eye(3)})
    rec.close()
    found = read(rec.path)
    assert found["/plan/params"]["rows"] == 5 and found["/plan/params/mean"]["rows"] == 5
    assert found["/plan/state/sigma"]["rows"] == 1
    assert not any("/C" in e for e in found), "matrices are left out"


def test_sorted_returns_are_thinned_to_few_bars() -> None:
    values = np.arange(1000.0)[::-1]
    thin = R._thin(values, R._BARS)
    assert thin.size == R._BARS and thin[0] == 999 and thin[-1] == 0 and (np.diff(thin) < 0).all()
    assert R._thin(values[:7], R._BARS).size == 7


def test_train_and_race(tmp_path: Path) -> None:
    rec = R.open_recording("save", tmp_path, "test-train", "agent")
    for step in range(5):
        rec.log_train(step * 10, {"loss": 1.0 / (step + 1), "val/obs mse": 0.5, "kl": float("nan")}, env_step=step)
    rec.log_eval(1000, 123.0)
    rec.close()
    found = read(rec.path)
    assert found["/train/loss"]["rows"] == 5 and found["/train/val/obs_mse"]["rows"] == 5
    assert "/train/kl" not in found, "non-finite values are not plotted"
    assert sorted(column(found["/train/loss"], "model_step")) == [0, 10, 20, 30, 40]
    assert found["/train/eval_return"]["timelines"] >= {"env_step"}

    rec = R.open_recording("save", tmp_path, "test-race", "race")
    assert rec.path == tmp_path / "recording-2.rrd", "an existing recording is never overwritten"
    axis = np.linspace(-2, 2, 32)
    image = -(axis[None, :] ** 2 + axis[:, None] ** 2)
    rec.log_terrain("bowl", image, -2.0, 2.0, optimum=(0.0, 0.0))
    hook = rec.race_callback(seeds=1)
    for name in ("cem", "ga"):
        for seed in (0, 1):
            opt = planner.make_optimizer(name, shape=(2,), low=-2.0, high=2.0, seed=seed, population=12, elites=3)
            planner.optimize(opt, lambda c: -(c**2).sum(-1), 3,
                             callback=lambda i, c, r, s, n=name, k=seed: hook("bowl", n, k, i, c, r, s))
    rec.close()
    found = read(rec.path)
    assert found["/race/bowl/map/terrain"]["static"] == 1
    for name in ("cem", "ga"):
        points = found[f"/race/bowl/map/{name}"]
        assert points["rows"] == 3 and {"race_iter", "evaluations"} <= points["timelines"]
        assert sorted(column(points, "evaluations")) == [12, 24, 36]
        xy = np.array([p for row in column(points, "Points2D:positions") for p in row])
        assert xy.shape == (36, 2) and (xy >= 0).all() and (xy <= 32).all(), "points in the image's pixels"
        best = [v[0] for v in column(found[f"/race/bowl/best/{name}"], "Scalars:scalars")]
        assert best == sorted(best), "best so far never falls"
    assert not any("seed1" in e for e in found), "only seeds below `seeds` are drawn"


def test_off_writes_nothing_and_never_imports_rerun(tmp_path: Path) -> None:
    code = f"""
import sys
from world_model import cli as _cli
from world_model import recording as _recording
import planner, torch
from pathlib import Path
p = _cli.ArgumentParser(); _recording.add_rerun_args(p)
args = p.parse_args(["--rerun", "off"])
rec = _recording.recording_from_args(args, Path({str(tmp_path)!r}) / "out", "x")
cb = rec.plan_callback(0, 0)
assert cb is None and not rec.heavy(0) and rec.top_candidates() is None and rec.path is None
opt = planner.make_optimizer("cem", shape=(3, 1), population=8, elites=2)
planner.optimize(opt, lambda c: -(c**2).sum((-1, -2)), 2, callback=cb)
rec.log_env(0, 0, action=[0.1], reward=1.0, episode_return=1.0, frame=lambda: 1 / 0)
rec.log_imagined(0, 0, None); rec.log_predicted(0, 0, 1.0); rec.log_train(0, {{"loss": 1.0}})
rec.log_eval(0, 1.0); rec.log_text("hi"); rec.close()
race = _recording.open_race_recording("off", None, "x")
race.log_terrain("t", [[0, 1], [1, 0]], 0, 1); assert race.race_callback() is None; race.close()
assert "rerun" not in sys.modules, sorted(m for m in sys.modules if "rerun" in m)
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_S, cwd=ROOT)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]
    assert list(tmp_path.iterdir()) == [], "off writes nothing"


def test_cli_options() -> None:
    p = ArgumentParser()
    R.add_rerun_args(p)
    args = p.parse_args([])
    assert (args.rerun, args.rerun_every, args.rerun_top) == ("save", R.DEFAULT_EVERY, R.DEFAULT_TOP)
    assert p.parse_args(["--rerun", "spawn", "--rerun-every", "3"]).rerun_every == 3
    for bad in (["--rerun", "maybe"], ["--rerun-every", "0"], ["--rerun-top", "x"]):
        with pytest.raises(UsageError):
            p.parse_args(bad)
    with pytest.raises(ValueError, match="layout"):
        R.open_recording("off", None, "x", "dashboard")


def test_sigterm_still_leaves_a_complete_file(tmp_path: Path) -> None:
    code = f"""
import sys, time
from world_model import recording as _recording
from pathlib import Path
rec = _recording.open_recording("save", Path({str(tmp_path)!r}), "term", "mpc")
try:
    for d in range(10**9):
        rec.log_env(d, d, reward=1.0, episode_return=float(d))
        if d == 50:
            print("ready", flush=True)
        time.sleep(0.001)
finally:
    rec.close()
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "ready"  # the event: 51 rows logged
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(HANG_S) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            proc.kill()
    path = tmp_path / "recording.rrd"
    done = subprocess.run([R.viewer_binary(), "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]
    assert read(path)["/env/reward"]["rows"] > 50


def test_view_run_refuses_bad_input(tmp_path: Path) -> None:
    bad = tmp_path / "notes.rrd"
    bad.write_text("not a recording")
    assert "not a rerun recording" in one_line_error(run_script("view_run", bad, timeout=HANG_S), 2, "view_run")
    missing = one_line_error(run_script("view_run", tmp_path / "none.rrd", timeout=HANG_S), 2, "view_run")
    assert "no such recording" in missing
    assert "--size" in one_line_error(run_script("view_run", bad, "--size", "big", timeout=HANG_S), 2, "view_run")


def test_screenshot_shows_the_run(tmp_path: Path) -> None:
    if not R.software_vulkan():
        pytest.skip("no Vulkan driver: apt-get install mesa-vulkan-drivers (CI installs it)")
    synthetic_run(tmp_path, decisions=4, iterations=2, every=2, population=12, elites=4)
    png = tmp_path / "shot.png"
    done = run_script("view_run", tmp_path, "--screenshot", png, "--size", "960x540", timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]
    import matplotlib.image

    image = matplotlib.image.imread(png)[..., :3]
    assert image.shape[:2] == (540, 960)
    assert image.std() > 0.02 and len(np.unique((image * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 100
    # The camera frame's colour is on screen: the data was loaded and drawn, not only the viewer's chrome.
    orange = np.abs(image * 255 - np.array(ORANGE)).max(-1) < 12
    assert orange.sum() > 2000, orange.sum()


def test_blueprints_build_for_every_layout(tmp_path: Path) -> None:
    for layout in R.LAYOUTS:
        rec = R.open_recording("save", tmp_path / layout, f"test-{layout}", layout)
        rec.log_text(json.dumps({"layout": layout}))
        rec.close()
        found = read(rec.path)  # a complete file that reads back, with the blueprint's text entry in it
        assert found["/log"]["rows"] == 1, sorted(found)
