"""data.envs: task names, action repeat against raw dm-control, seeding, shapes, actions, rendering errors."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import HANG_S

from data.collect import random_policy, run_episode
from data.envs import (
    ACTION_REPEAT,
    Env,
    UnknownTaskError,
    make_env,
    resolve_task,
    task_names,
)

ROOT = Path(__file__).resolve().parent.parent


def _flat(observation) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in observation.values()])


@pytest.mark.parametrize(("name", "repeat", "steps"), [("cartpole-swingup", 8, 80), ("cheetah-run", 4, 40)])
def test_action_repeat_sums_rewards_and_divides_the_episode(name: str, repeat: int, steps: int) -> None:
    from dm_control import suite

    env = make_env(name, seed=3, episode_steps=steps)
    assert env.action_repeat == repeat == ACTION_REPEAT[name.split("-")[0]]
    assert env.max_decisions == steps // repeat
    raw = suite.load(*resolve_task(name), task_kwargs={"random": 3})
    ts = raw.reset()
    np.testing.assert_array_equal(env.reset(), _flat(ts.observation))
    rng = np.random.default_rng(0)
    decisions, done = 0, False
    while not done:
        action = rng.uniform(-1, 1, size=env.action_shape)
        obs, reward, done = env.step(action)
        expected = 0.0
        for _ in range(repeat):
            ts = raw.step(action)
            expected += ts.reward
        decisions += 1
        np.testing.assert_allclose(reward, expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(obs, _flat(ts.observation))
    assert decisions == steps // repeat
    assert env.physics.data.time == pytest.approx(raw.physics.data.time)


def test_same_seed_same_episode_different_seed_different() -> None:
    def episode(seed: int) -> dict[str, np.ndarray]:
        env = make_env("cartpole-swingup", seed=seed, episode_steps=80)
        return run_episode(env, random_policy(env, seed=0))

    a, b, c = episode(1), episode(1), episode(2)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["obs"][0], c["obs"][0])  # different initial state
    # reset(seed=...) overrides the construction seed for that episode
    e1, e2 = make_env("cartpole-swingup", seed=1), make_env("cartpole-swingup", seed=2)
    np.testing.assert_array_equal(e1.reset(seed=7), e2.reset(seed=7))
    # successive episodes of one env differ (the task's generator advances)
    assert not np.array_equal(e1.reset(), e1.reset())


@pytest.mark.parametrize(
    ("name", "obs_shape", "action_shape", "keys"),
    [
        ("cartpole-swingup", (5,), (1,), ("position", "velocity")),
        ("cheetah-run", (17,), (6,), ("position", "velocity")),
        ("walker-walk", (24,), (6,), ("orientations", "height", "velocity")),
    ],
)
def test_proprio_shapes_dtypes_and_order(name: str, obs_shape: tuple, action_shape: tuple, keys: tuple) -> None:
    from dm_control import suite

    env = make_env(name, episode_steps=4 * ACTION_REPEAT[name.split("-")[0]])
    assert (env.obs_kind, env.obs_shape, env.action_shape, env.obs_keys) == ("proprio", obs_shape, action_shape, keys)
    for bound in (env.action_low, env.action_high):
        assert bound.dtype == np.float32 and bound.shape == action_shape
    obs = env.reset()
    assert obs.dtype == np.float32 and obs.shape == obs_shape
    # documented order: the task's own, which is what dm-control's flat_observation concatenates
    flat = suite.load(*resolve_task(name), task_kwargs={"random": 0}, environment_kwargs={"flat_observation": True})
    np.testing.assert_allclose(obs, flat.reset().observation["observations"], rtol=1e-6)
    obs, reward, done = env.step(np.zeros(action_shape))
    assert obs.dtype == np.float32 and obs.shape == obs_shape and isinstance(reward, float) and not done


def test_pixels_shape_dtype_and_render() -> None:
    env = make_env("cartpole-swingup", pixels=True, episode_steps=16)
    assert (env.obs_kind, env.obs_shape) == ("pixels", (64, 64, 3))
    ep = run_episode(env, random_policy(env, seed=0))
    assert ep["pixels"].shape == (3, 64, 64, 3) and ep["pixels"].dtype == np.uint8
    assert ep["pixels"].std() > 0  # a real picture, not a blank frame
    assert env.render(32).shape == (32, 32, 3)


def test_names_aliases_and_unknown_tasks() -> None:
    from dm_control import suite

    names = task_names()
    assert len(names) == len(suite.ALL_TASKS) and "finger-turn_easy" in names and "point_mass-easy" in names
    assert resolve_task("finger-turn_easy") == ("finger", "turn_easy")
    assert resolve_task("point_mass-easy") == ("point_mass", "easy")
    assert resolve_task("cup-catch") == resolve_task("ball_in_cup-catch") == ("ball_in_cup", "catch")
    env = make_env("cup-catch", episode_steps=8)
    assert env.task == "ball_in_cup-catch" and env.action_repeat == 4
    for bad, closest in [("cartpole-swingupp", "cartpole-swingup"), ("cartpole", "cartpole-swingup")]:
        with pytest.raises(UnknownTaskError) as info:
            resolve_task(bad)
        assert isinstance(info.value, ValueError)
        msg = str(info.value)
        assert msg.startswith(f"unknown task {bad!r}; closest: ") and closest in msg
    with pytest.raises(UnknownTaskError, match="domain one of: .*cartpole"):
        make_env("zzz-qqq")


def test_action_validation_and_clipping() -> None:
    a, b = make_env("cartpole-swingup", seed=0), make_env("cartpole-swingup", seed=0)
    a.reset(), b.reset()
    np.testing.assert_array_equal(a.step(np.array([5.0]))[0], b.step(np.array([1.0]))[0])
    with pytest.raises(ValueError, match=r"shape \[1\]"):
        a.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        a.step(np.array([np.nan]))


def test_episode_length_checks_and_done() -> None:
    with pytest.raises(ValueError, match="multiple of the action repeat"):
        make_env("cartpole-swingup", episode_steps=50)
    for bad in (0, -8, 2.5):
        with pytest.raises(ValueError, match="episode_steps"):
            make_env("cartpole-swingup", episode_steps=bad)
    with pytest.raises(ValueError, match="action_repeat"):
        make_env("cartpole-swingup", action_repeat=0)
    env = make_env("cartpole-swingup", action_repeat=3, episode_steps=9)
    assert isinstance(env, Env) and env.max_decisions == 3
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    env.reset()
    dones = [env.step(np.zeros(1))[2] for _ in range(3)]
    assert dones == [False, False, True]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))


def test_render_unavailable_is_a_clear_render_error() -> None:
    code = textwrap.dedent(
        """
        from data.envs import RenderError, make_env
        make_env("cartpole-swingup")  # proprio needs no renderer
        try:
            make_env("cartpole-swingup", pixels=True)
        except RenderError as e:
            assert isinstance(e, RuntimeError)
            print("RENDER-ERROR", e)
        """
    )
    env = {**os.environ, "MUJOCO_GL": "off"}
    env.pop("PYOPENGL_PLATFORM", None)
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=HANG_S)
    assert run.returncode == 0, run.stderr
    assert "RENDER-ERROR cannot render cartpole-swingup" in run.stdout and "MUJOCO_GL" in run.stdout


def test_terminated_and_truncated() -> None:
    import dm_env

    env = make_env("cartpole-swingup", seed=0, episode_steps=16)  # 2 decisions of 8 env steps
    assert not env.terminated and not env.truncated
    env.reset()
    assert env.step(np.zeros(1))[2] is False and not env.terminated and not env.truncated
    assert env.step(np.zeros(1))[2] is True and env.truncated and not env.terminated  # the step cap
    assert not bool(run_episode(env, random_policy(env, 0))["terminated"])
    real_step = env.dm_env.step

    def ends(kind):  # the task ending the episode itself on its next step
        def step(action):
            ts = real_step(action)
            return kind(reward=ts.reward, observation=ts.observation)

        return step

    for kind, terminated in ((dm_env.termination, True), (dm_env.truncation, False)):  # discount 0 vs 1
        env.dm_env.step = ends(kind)
        env.reset()
        assert not env.terminated and not env.truncated
        obs, reward, done = env.step(np.zeros(1))
        assert done and env.terminated is terminated and env.truncated is not terminated
        assert bool(run_episode(env, random_policy(env, 0))["terminated"]) is terminated
    env.dm_env.step = real_step
