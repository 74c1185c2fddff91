"""data.gym_envs: Gymnasium tasks by name (gym:ENV_ID, gym:MODULE:ENV_ID), terminated vs truncated, spaces,
refusals, seeding, and their episodes through the store and the sampler."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")

import gymnasium  # noqa: E402
from gymnasium.spaces.utils import flatten  # noqa: E402

from data.collect import random_policy, run_episode  # noqa: E402
from data.envs import RenderError, UnknownTaskError, default_action_repeat, make_env, resolve_task  # noqa: E402
from data.gym_envs import GymEnv, MissingExtraError  # noqa: E402
from data.sampler import SequenceSampler  # noqa: E402
from data.spec import TaskSpec  # noqa: E402
from data.store import DatasetMeta, EpisodeStore  # noqa: E402

TOY = "gym:gym_toy_env:ToyPoint-v0"  # tests/gym_toy_env.py, importable as the tests' folder is on sys.path


def play(env, actions) -> list[tuple[np.ndarray, float, bool]]:
    return [env.step(a) for a in actions]


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg and msg
    return msg


def test_pendulum_never_terminates_and_is_truncated_at_its_200_step_cap() -> None:
    env = make_env("gym:Pendulum-v1", seed=0)
    assert isinstance(env, GymEnv) and env.task == "gym:Pendulum-v1"
    assert (env.action_repeat, env.episode_steps, env.max_decisions) == (1, 200, 200)
    assert env.obs_kind == "proprio" and env.obs_shape == (3,) and env.action_shape == (1,)
    np.testing.assert_array_equal(env.action_low, [-2.0])
    np.testing.assert_array_equal(env.action_high, [2.0])
    assert env.action_low.dtype == env.action_high.dtype == np.float32
    obs = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (3,)
    assert not env.terminated and not env.truncated
    for t in range(1, 201):
        obs, reward, done = env.step(np.array([0.5], np.float32))
        assert obs.dtype == np.float32 and isinstance(reward, float)
        assert done == (t == 200) and env.truncated == (t == 200) and not env.terminated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(1))
    ep = run_episode(env, random_policy(env, 0), seed=1)
    assert ep["obs"].shape == (201, 3) and ep["terminated"].shape == () and not ep["terminated"]
    shorter = make_env("gym:Pendulum-v1", episode_steps=7)  # our cap, not Gymnasium's TimeLimit
    assert len(run_episode(shorter, random_policy(shorter, 0))["reward"]) == 8 and shorter.truncated


def test_hopper_terminates_when_it_falls_and_exposes_mujoco() -> None:
    env = make_env("gym:Hopper-v5", seed=0)
    assert (env.episode_steps, env.obs_shape, env.action_shape) == (1000, (11,), (3,))
    ep = run_episode(env, random_policy(env, 0), seed=0)  # random actions topple it within a few dozen steps
    assert env.terminated and not env.truncated and bool(ep["terminated"])
    assert 1 < len(ep["reward"]) < 1001
    assert ep["obs"].dtype == np.float32 and ep["action"].dtype == np.float32
    assert env.control_timestep() == pytest.approx(0.008)  # frame skip 4 × 0.002 s
    raw = env.gym_env.unwrapped
    assert raw.model.nq == 6 and raw.data.qpos.shape == (6,)  # what a true-simulator evaluator reads
    # a constant action topples it too; and reset clears the flags
    env.reset(seed=3)
    assert not env.terminated and not env.truncated
    done, n = False, 0
    while not done:
        _, _, done = env.step(np.array([1.0, -1.0, 1.0]))
        n += 1
    assert env.terminated and n < 1000
    frame = env.render(16)
    assert frame.shape == (16, 16, 3) and frame.dtype == np.uint8


def test_half_cheetah_shapes_and_cap() -> None:
    env = make_env("gym:HalfCheetah-v5", seed=0, episode_steps=20)
    assert env.obs_shape == (17,) and env.action_shape == (6,)
    np.testing.assert_array_equal(env.action_low, -np.ones(6))
    np.testing.assert_array_equal(env.action_high, np.ones(6))
    ep = run_episode(env, random_policy(env, 0))
    assert ep["obs"].shape == (21, 17) and ep["action"].shape == (21, 6) and env.truncated and not env.terminated
    assert make_env("gym:HalfCheetah-v5").episode_steps == 1000
    spec = TaskSpec.from_env(env)
    assert (spec.task, spec.action_repeat, spec.obs_shape, spec.action_shape) == ("gym:HalfCheetah-v5", 1, (17,), (6,))


def test_action_repeat_sums_rewards() -> None:
    one, two = make_env("gym:Pendulum-v1", seed=4), make_env("gym:Pendulum-v1", seed=4, action_repeat=2)
    assert (two.action_repeat, two.max_decisions) == (2, 100)
    one.reset()
    two.reset()
    a = np.array([1.0], np.float32)
    r1 = one.step(a)[1] + one.step(a)[1]
    obs1 = one.step(a)[0]
    obs2, r2, _ = two.step(a)
    assert r2 == pytest.approx(r1) and not np.array_equal(obs1, obs2)  # two env steps per decision
    with pytest.raises(ValueError, match="multiple of the action repeat"):
        make_env("gym:Pendulum-v1", action_repeat=3)  # 200 is not a multiple of 3


def test_own_module_env_terminates_when_it_leaves_the_interval() -> None:
    import gym_toy_env  # noqa: F401  (what gym:gym_toy_env:... imports; here to read its constants)

    env = make_env(TOY, seed=0)
    assert env.task == TOY and env.episode_steps == gym_toy_env.MAX_STEPS  # the registered max_episode_steps
    assert env.obs_shape == (2,) and env.action_shape == (1,)
    ep = run_episode(env, lambda obs: np.ones(1, np.float32))  # x grows by 0.1 a step: out after ~11 steps
    assert bool(ep["terminated"]) and env.terminated and not env.truncated
    assert 10 <= len(ep["reward"]) - 1 <= 12 and ep["obs"][-1, 0] > 1.0
    ep = run_episode(env, lambda obs: np.zeros(1, np.float32))  # stays put: cut at the cap
    assert len(ep["reward"]) == gym_toy_env.MAX_STEPS + 1 and not bool(ep["terminated"]) and env.truncated
    assert resolve_task(TOY) == ("gym", "gym_toy_env:ToyPoint-v0") and default_action_repeat(TOY) == 1
    with pytest.raises(RenderError, match="no rgb_array render mode"):
        env.render()


def test_dict_observations_are_flattened() -> None:
    env = make_env("gym:gym_toy_env:ToyPointDict-v0", seed=2)
    assert env.obs_shape == (2,)
    obs = env.reset()
    raw = env.gym_env.unwrapped
    want = flatten(env.gym_env.observation_space, {"pos": np.array([raw.x]), "vel": np.array([raw.v])})
    np.testing.assert_array_equal(obs, want.astype(np.float32))
    assert obs.dtype == np.float32


def test_refusals_are_one_line() -> None:
    for call in (make_env, resolve_task, default_action_repeat):  # the names' checks build it once too
        with pytest.raises(ValueError, match=r"unsupported action space Discrete\(2\)") as e:
            call("gym:CartPole-v1")
        one_line(e)
    with pytest.raises(ValueError, match="finite low and high") as e:
        make_env("gym:gym_toy_env:ToyPointUnbounded-v0")
    one_line(e)
    with pytest.raises(UnknownTaskError, match="Hopper-v5") as e:  # the closest ids are offered
        make_env("gym:Hoper-v5")
    assert "'Hoper-v5'" in one_line(e)
    with pytest.raises(UnknownTaskError, match="did not register it") as e:
        make_env("gym:gym_toy_env:NoSuch-v0")
    one_line(e)
    for bad in ("gym:no_such_module_xyz:Toy-v0", "gym:no_such_pkg_xyz.sub:Toy-v0"):
        with pytest.raises(UnknownTaskError, match="cannot import module 'no_such") as e:
            make_env(bad)
        one_line(e)
    with pytest.raises(UnknownTaskError, match="malformed") as e:
        resolve_task("gym:")
    one_line(e)
    with pytest.raises(ValueError, match="proprio only") as e:
        make_env("gym:Pendulum-v1", pixels=True)
    one_line(e)
    env = make_env("gym:Pendulum-v1")
    env.reset()
    with pytest.raises(ValueError, match=r"shape \[1\]"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan]))


def test_missing_gymnasium_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # `import gymnasium` now fails as if not installed
    for call in (lambda: make_env("gym:Hopper-v5"), lambda: default_action_repeat("gym:Hopper-v5")):
        with pytest.raises(MissingExtraError, match=r"needs the gym extra: pip install -e '\.\[gym\]'") as e:
            call()
        one_line(e)


def test_script_task_checks_accept_gym_names() -> None:
    from world_model import cli

    cli.check_task("gym:Hopper-v5")
    cli.check_task(TOY)
    with pytest.raises(cli.UsageError, match="--task: unknown Gymnasium id"):
        cli.check_task("gym:Hoper-v5")
    with pytest.raises(cli.UsageError, match="Discrete"):
        cli.check_task("gym:CartPole-v1")


def test_seeding() -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, size=(30, 3)).astype(np.float32)
    a, b, c = (make_env("gym:Hopper-v5", seed=s) for s in (5, 5, 6))
    oa, ob, oc = a.reset(), b.reset(), c.reset()
    np.testing.assert_array_equal(oa, ob)
    assert not np.array_equal(oa, oc)
    for (x, rx, dx), (y, ry, dy) in zip(play(a, actions[:10]), play(b, actions[:10]), strict=True):
        np.testing.assert_array_equal(x, y)
        assert rx == ry and dx == dy
    # reset() without a seed continues each env's stream: the same second episode, a new start
    second_a, second_b = a.reset(), b.reset()
    np.testing.assert_array_equal(second_a, second_b)
    assert not np.array_equal(second_a, oa)
    # reset(seed=k) reseeds: the construction seed's first start again, whatever came before
    np.testing.assert_array_equal(c.reset(seed=5), oa)
    np.testing.assert_array_equal(a.reset(seed=9), make_env("gym:Hopper-v5", seed=0).reset(seed=9))
    # whole recorded episodes
    e1, e2 = (run_episode(make_env(TOY, seed=1), random_policy(make_env(TOY), 3), seed=7) for _ in range(2))
    for k in e1:
        np.testing.assert_array_equal(e1[k], e2[k])


def test_episodes_through_the_store_and_sampler(tmp_path: Path) -> None:
    env = make_env(TOY, seed=0)
    store = EpisodeStore.create_or_open(tmp_path, DatasetMeta.from_env(env))
    assert store.meta.task == TOY
    ends = run_episode(env, lambda obs: np.ones(1, np.float32))  # terminates, 12 rows or so
    capped = run_episode(make_env(TOY, seed=1, episode_steps=30), lambda obs: np.zeros(1, np.float32))
    assert ends["obs"][0, 0] != capped["obs"][0, 0]  # which episode a chunk is from: its first x
    store.append(ends)
    store.append(capped)
    assert bool(store.load(0)["terminated"]) and not bool(store.load(1)["terminated"])
    rows = len(ends["reward"])
    batch = SequenceSampler(store, batch=64, length=20, seed=0).sample()
    short = batch["obs"][:, 0, 0].numpy() == ends["obs"][0, 0]  # chunks of the terminated (short) episode
    assert short.any() and (~short).any()
    m, term = batch["mask"].numpy(), batch["terminal"].numpy()
    assert (m[short, :rows] == 1).all() and (m[short, rows:] == 0).all() and (m[~short] == 1).all()
    assert (term[short, rows - 1] == 1).all() and term.sum() == short.sum()
    assert gymnasium.spec("Pendulum-v1").max_episode_steps == 200  # the registry the defaults come from
