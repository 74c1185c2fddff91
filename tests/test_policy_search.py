"""scripts/policy_search.py end to end, and the policies it saves run by run_mpc.py (--policy, --policy-prior)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script

KEYS = {"task", "optimizer", "settings", "model", "seed", "returns", "mean", "stderr", "env_steps", "decisions",
        "ms_per_decision", "history"}
TINY = ["--generations", 3, "--population", 6, "--rollouts", 2, "--horizon", 8, "--episodes", 2,
        "--episode-steps", 48, "--rerun", "off"]


def test_sim_search_saves_a_policy_that_run_mpc_reproduces(tmp_path: Path) -> None:
    out = tmp_path / "search"
    r = run_script("policy_search", "--task", "cartpole-swingup", "--model", "sim", "--optimizer", "cem",
                   "--policy", "mlp", "--hidden", 4, *TINY, "--elites", 2, "--opt", "min_std=0.05", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= KEYS and res["optimizer"] == "cem" and res["model"] == "sim"
    assert len(res["returns"]) == 2 and res["decisions"] == 2 * 6 and res["env_steps"] == 2 * 48
    s = res["settings"]
    assert (s["policy"], s["dim"], s["rollouts"], s["horizon"], s["population"], s["elites"], s["min_std"]) == (
        "mlp", 4 * 5 + 4 + 4 + 1, 2, 8, 6, 2, 0.05)
    h = res["history"]
    assert [row["generation"] for row in h] == [0, 1, 2] and [row["evaluations"] for row in h] == [6, 12, 18]
    assert all(row["best"] >= row["mean"] and row["std"] >= 0 for row in h)
    assert [row["best_so_far"] for row in h] == sorted(row["best_so_far"] for row in h)
    assert res["search"]["evaluations"] >= 18 and res["search"]["estimate"] >= h[-1]["best_so_far"] - 1e-4

    from planner.policies import MLPPolicy
    from world_model.policy_files import load_policy

    policy, theta = load_policy(out / "policy.pt")
    assert isinstance(policy, MLPPolicy) and policy.hidden == 4 and theta.shape == (policy.dim,)
    # run-mpc runs the saved policy as a fixed controller on the same episodes: the same returns.
    run = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--policy", out / "policy.pt",
                     "--episodes", 2, "--episode-steps", 48, "--rerun", "off", "--out", tmp_path / "run")
    assert run.returncode == 0, run.stderr[-2000:]
    again = json.loads((tmp_path / "run" / "results.json").read_text())
    assert again["optimizer"] == "policy" and again["settings"] == {"policy": str(out / "policy.pt")}
    assert again["returns"] == pytest.approx(res["returns"], abs=1e-9)
    # And as a prior for planning.
    prior = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--policy-prior",
                       out / "policy.pt", "--preset", "tiny", "--episodes", 1, "--episode-steps", 24, "--rerun",
                       "off", "--out", tmp_path / "prior")  # fmt: skip
    assert prior.returncode == 0, prior.stderr[-2000:]
    assert json.loads((tmp_path / "prior" / "results.json").read_text())["decisions"] == 3


def test_searched_linear_policy_beats_the_zero_policy(tmp_path: Path) -> None:
    """Quality, not only running: on the same episodes, the searched θ scores above θ = 0 (no action)."""
    from world_model.policy_files import load_policy, save_policy

    out = tmp_path / "search"
    r = run_script("policy_search", "--task", "cartpole-swingup", "--model", "sim", "--optimizer", "cem",
                   "--generations", 6, "--population", 16, "--elites", 4, "--rollouts", 2, "--horizon", 25,
                   "--episodes", 2, "--episode-steps", 200, "--rerun", "off", "--out", out)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    searched = json.loads((out / "results.json").read_text())["returns"]
    policy, theta = load_policy(out / "policy.pt")
    save_policy(tmp_path / "zero.pt", policy, torch.zeros_like(theta))
    zero = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--policy", tmp_path / "zero.pt",
                      "--episodes", 2, "--episode-steps", 200, "--rerun", "off", "--out", tmp_path / "zero")
    assert zero.returncode == 0, zero.stderr[-2000:]
    baseline = json.loads((tmp_path / "zero" / "results.json").read_text())["returns"]
    assert sum(searched) > sum(baseline) + 5, (searched, baseline)


@pytest.fixture
def random_model(tiny_dataset: Path, tmp_path: Path) -> Path:
    """An untrained tiny RSSM checkpoint for ``tiny_dataset`` (naming it as its data), in train-model's format."""
    from data.store import EpisodeStore
    from world_model.learned.checkpoint import save_checkpoint
    from world_model.learned.rssm import RSSM
    from world_model.presets import PRESETS

    spec = EpisodeStore.open(tiny_dataset).meta.spec
    config = PRESETS["tiny"].model
    torch.manual_seed(0)
    model = RSSM.from_config(config, spec.obs_kind, spec.obs_shape, spec.action_dim)
    out = tmp_path / "model"
    out.mkdir()
    save_checkpoint(out, model, config, spec, extra={"data": str(tiny_dataset)})
    return out


def test_model_search(random_model: Path, tmp_path: Path) -> None:
    tiny_model = random_model
    out = tmp_path / "search"
    r = run_script("policy_search", "--model", tiny_model, "--optimizer", "cmaes", *TINY, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert res["task"] == "cartpole-swingup" and res["model"] == str(tiny_model)
    assert len(res["settings"]["starts"]) == 2 and all(len(pair) == 2 for pair in res["settings"]["starts"])
    assert len(res["history"]) == 3 and torch.load(out / "policy.pt", weights_only=True)["kind"] == "linear"
    prior = run_script("run_mpc", "--model", tiny_model, "--policy-prior", out / "policy.pt", "--preset", "tiny",
                       "--episodes", 1, "--episode-steps", 16, "--rerun", "off", "--out", tmp_path / "prior")
    assert prior.returncode == 0, prior.stderr[-2000:]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--task", "cartpole-swingup", "--optimizer", "cemm"], "unknown 'cemm'"),
        (["--task", "cartpole-swingup", "--optimizer", "nelder-mead", "--population", 8], "does not use --population"),
        (["--task", "cartpole-swingup", "--optimizer", "cem", "--opt", "sigma0=0.3"], "does not use --sigma0"),
        (["--task", "cartpole-swingup", "--opt", "oops"], "expected KEY=VALUE"),
        (["--task", "cartpole-swingup", "--discount", "0"], "--discount must be in (0, 1]"),
        (["--optimizer", "cem"], "--task is required with --model sim"),
        (["--task", "cartpole-swingup", "--hidden", 8], "--hidden applies to --policy mlp only"),
        (["--task", "cartpole-swingup", "--policy", "rnn"], "invalid choice: 'rnn'"),
    ],
)
def test_bad_inputs_exit_2(args: list, needle: str, tmp_path: Path) -> None:
    r = run_script("policy_search", "--model", "sim", *args, "--rerun", "off", "--out", tmp_path / "x")
    assert needle in one_line_error(r, 2, "policy_search")
    assert not (tmp_path / "x" / "results.json").exists()


def test_run_mpc_refuses_bad_policies(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"nope")
    base = ["--model", "sim", "--episodes", 1, "--episode-steps", 16, "--rerun", "off"]
    r = run_script("run_mpc", "--task", "cartpole-swingup", *base, "--policy", junk, "--out", tmp_path / "a")
    assert "--policy: " in one_line_error(r, 2, "run_mpc") and "unreadable" in r.stderr
    from planner.policies import LinearPolicy
    from world_model.policy_files import save_policy

    save_policy(tmp_path / "p.pt", LinearPolicy(5, -1.0, 1.0), torch.zeros(6))
    r = run_script("run_mpc", "--task", "reacher-easy", *base, "--policy-prior", tmp_path / "p.pt",
                   "--out", tmp_path / "b")  # fmt: skip
    assert "observes [5] vectors, the task gives [6]" in one_line_error(r, 2, "run_mpc")
    r = run_script("run_mpc", "--task", "cartpole-swingup", *base, "--policy", tmp_path / "p.pt", "--policy-prior",
                   tmp_path / "p.pt", "--out", tmp_path / "c")  # fmt: skip
    assert "not both" in one_line_error(r, 2, "run_mpc")
    for flag in (["--optimizer", "cem"], ["--preset", "cpu"], ["--noise", "0.1"], ["--horizon", "5"]):
        r = run_script("run_mpc", "--task", "cartpole-swingup", *base, "--policy", tmp_path / "p.pt", *flag,
                       "--out", tmp_path / "d")  # fmt: skip
        assert f"--policy runs the policy without planning, so {flag[0]} does not apply" in one_line_error(
            r, 2, "run_mpc")
        assert not (tmp_path / "d" / "results.json").exists()
