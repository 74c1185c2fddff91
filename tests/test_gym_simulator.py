"""The Gymnasium simulator evaluators: per-decision rewards equal the real env's steps, terminations included."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from conftest import run_script

from planner import MPC, RolloutEvaluator, make_optimizer
from world_model.sim.gym_simulator import (
    DeepCopySimulatorEvaluator,
    GymSimulatorEvaluator,
    clone_env,
    gym_simulator_for,
)

MUJOCO_ENVS = ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5", "Swimmer-v5"]


def _env(name: str, seed: int = 0, warmup: int = 20, **kwargs: Any) -> gym.Env:
    """A reset env stepped ``warmup`` seeded random actions, so the state is mid-episode."""
    env = gym.make(name, **kwargs)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(warmup):
        _, _, terminated, _, _ = env.step(env.action_space.sample())
        assert not terminated, "warm-up fell: pick another seed"
    return env


def _candidates(n: int, h: int, a: int, seed: int = 0, scale: float = 1.3) -> torch.Tensor:
    """Uniform in ±``scale``: with scale > 1 some actions are out of bounds (both sides clip them)."""
    return (torch.rand(n, h, a, generator=torch.Generator().manual_seed(seed)) * 2 - 1) * scale


def _real_mujoco(env: gym.Env, plan: np.ndarray, repeat: int) -> tuple[np.ndarray, int | None, np.ndarray]:
    """Step the real (unwrapped) env through ``plan [H, A]`` from its state, then restore every byte of its data.

    Returns per-decision rewards ``[H]`` (0 after termination), the env step that terminated (or None) and the
    qpos after the last decision reached.
    """
    u = env.unwrapped
    saved = mujoco.MjData(u.model)
    mujoco.mj_copyData(saved, u.model, u.data)
    rewards, ended = np.zeros(len(plan)), None
    try:
        for h, action in enumerate(np.clip(plan, u.action_space.low, u.action_space.high)):
            for _ in range(repeat):
                if ended is None:
                    _, reward, terminated, _, _ = u.step(action)
                    rewards[h] += reward
                    ended = h if terminated else None
                    if terminated:
                        break
            if ended is not None:
                break
        qpos = u.data.qpos.copy()
    finally:
        mujoco.mj_copyData(u.data, u.model, saved)
    return rewards, ended, qpos


@pytest.mark.parametrize(
    "name,repeat,kwargs",
    [
        ("HalfCheetah-v5", 2, {}),
        ("HalfCheetah-v5", 1, {"forward_reward_weight": 2.0, "ctrl_cost_weight": 0.3}),
        ("Hopper-v5", 1, {}),
        ("Hopper-v5", 2, {"healthy_reward": 0.5, "ctrl_cost_weight": 0.01, "healthy_angle_range": (-0.4, 0.4)}),
        ("Walker2d-v5", 2, {}),
        ("Ant-v5", 1, {}),
        ("Ant-v5", 2, {"contact_cost_weight": 1e-3, "main_body": "torso", "contact_force_range": (-2.0, 2.0)}),
        ("Swimmer-v5", 3, {}),
    ],
)
def test_rewards_equal_real_env(name: str, repeat: int, kwargs: dict[str, Any]) -> None:
    env = _env(name, **kwargs)
    h, a = 6, env.action_space.shape[0]
    ev = GymSimulatorEvaluator(env, h, repeat)
    assert isinstance(ev, RolloutEvaluator) and ev.shape == (h, a)
    cand = _candidates(5, h, a, seed=1)
    result = ev.rollout(cand)
    assert result.returns.shape == (5,) and result.rewards.shape == (5, h) and result.states.shape[:2] == (5, h)
    assert result.returns.dtype == torch.float32
    for i in range(5):
        rewards, ended, qpos = _real_mujoco(env, cand[i].double().numpy(), repeat)
        torch.testing.assert_close(result.rewards[i], torch.tensor(rewards, dtype=torch.float32), rtol=1e-5, atol=1e-5)
        assert result.returns[i].item() == pytest.approx(rewards.sum(), rel=1e-5, abs=1e-5)
        if ended is None:  # the decision states are the env's own
            np.testing.assert_allclose(result.states[i, -1, : qpos.size].numpy(), qpos, rtol=1e-5, atol=1e-5)
    assert np.abs(result.rewards.numpy()).sum() > 0.1  # not a comparison of zeros
    ev.close()


def test_ant_contact_cost_equals_real_env() -> None:
    """Ant standing on the floor, contact cost weighted up so it dominates: cfrc_ext is reproduced."""
    env = _env("Ant-v5", contact_cost_weight=1.0)
    for _ in range(20):  # settle on its feet
        env.step(np.zeros(8))
    h = 5
    cand = _candidates(3, h, 8, seed=2) * 0.5
    result = GymSimulatorEvaluator(env, h).rollout(cand)
    u = env.unwrapped
    saved = mujoco.MjData(u.model)
    mujoco.mj_copyData(saved, u.model, u.data)
    contact = []
    for a in cand[0].double().numpy():
        contact.append(u.step(a)[4]["reward_contact"])
    mujoco.mj_copyData(u.data, u.model, saved)
    assert -sum(contact) > 5.0, contact  # the contact cost is a large part of the rewards
    for i in range(3):
        rewards, _, _ = _real_mujoco(env, cand[i].double().numpy(), 1)
        torch.testing.assert_close(result.rewards[i], torch.tensor(rewards, dtype=torch.float32), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name,action", [("Hopper-v5", 1.0), ("Hopper-v5", -1.0), ("Walker2d-v5", -1.0)])
@pytest.mark.parametrize("repeat", [1, 3])
def test_fall_ends_the_rewards(name: str, action: float, repeat: int) -> None:
    env = _env(name, warmup=5)
    h, a = 30, env.action_space.shape[0]
    plan = np.full((h, a), action)
    rewards, ended, _ = _real_mujoco(env, plan, repeat)
    assert ended is not None and ended < h - 1, "the plan must make it fall within the horizon"
    cand = torch.cat([torch.as_tensor(plan, dtype=torch.float32)[None], _candidates(2, h, a) * 0.2])
    ev = GymSimulatorEvaluator(env, h, repeat)
    got = ev.rollout(cand).rewards[0]
    torch.testing.assert_close(got, torch.tensor(rewards, dtype=torch.float32), rtol=1e-5, atol=1e-5)
    assert (got[ended + 1 :] == 0).all() and got[ended] != 0
    # Without terminate_when_unhealthy the rewards go on (with no healthy reward while unhealthy).
    env_on = _env(name, warmup=5, terminate_when_unhealthy=False)
    on = GymSimulatorEvaluator(env_on, h, repeat).rollout(cand).rewards[0]
    torch.testing.assert_close(on[: ended], got[: ended], rtol=1e-5, atol=1e-5)
    assert (on[ended + 1 :] != 0).any()


def test_env_continues_identically_after_planning_and_captures_each_decision() -> None:
    planned, untouched = _env("Hopper-v5", seed=4), _env("Hopper-v5", seed=4)
    ev = GymSimulatorEvaluator(planned, 4, nthread=0)
    rng = np.random.default_rng(4)
    for step in range(4):
        ev.capture(planned)
        cand = _candidates(8, 4, 3, seed=step)
        result = ev.rollout(cand)
        first = cand[0, 0].double().numpy()
        expected, _, _ = _real_mujoco(planned, cand[0, :1].double().numpy(), 1)
        assert result.rewards[0, 0].item() == pytest.approx(expected[0], rel=1e-5, abs=1e-6)
        action = rng.uniform(-1, 1, 3) if step % 2 else first.clip(-1, 1)
        obs_a, rew_a, *_ = planned.step(action)
        obs_b, rew_b, *_ = untouched.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b


def test_several_envs_and_shape_errors_and_nan() -> None:
    one, two = _env("Swimmer-v5", seed=1), _env("Swimmer-v5", seed=2)
    ev = GymSimulatorEvaluator(one, 3)
    cand = _candidates(4, 3, 2)
    single = [ev.evaluate(cand)]
    ev.capture(two)
    single.append(ev.evaluate(cand))
    ev.capture([one, two])
    torch.testing.assert_close(ev.evaluate(torch.stack([cand, cand])), torch.stack(single))
    with pytest.raises(ValueError, match=r"2 environments captured.*got \[4, 3, 2\]"):
        ev.evaluate(cand)
    ev.capture(one)
    with pytest.raises(ValueError, match=r"\[N, \*\[3, 2\]\].*got \[4, 5, 2\]"):
        ev.evaluate(torch.zeros(4, 5, 2))
    with pytest.raises(ValueError, match=r"E=2 environments but 1 state"):
        ev.evaluate(torch.zeros(2, 4, 3, 2))
    with pytest.raises(ValueError, match="expected a SwimmerEnv"):
        ev.capture(_env("Hopper-v5", warmup=0))
    cand[2, 1, 0] = float("nan")
    returns = ev.evaluate(cand)
    assert torch.isnan(returns[2]) and torch.isfinite(returns[[0, 1, 3]]).all()
    ev.close()
    with pytest.raises(RuntimeError, match="after close"):
        ev.evaluate(cand)
    with pytest.raises(ValueError, match="no batch reward for Pendulum-v1"):
        GymSimulatorEvaluator(gym.make("Pendulum-v1"), 3)


def test_diverged_rollout_gives_nan() -> None:
    env = _env("HalfCheetah-v5", warmup=2)
    env.unwrapped.data.qvel[:] = 1e11  # beyond MuJoCo's limit: the rollout resets, time stops matching
    ev = GymSimulatorEvaluator(env, 2)
    assert torch.isnan(ev.evaluate(_candidates(3, 2, 6))).all()


def test_clone_env_keeps_the_state_of_ezpickle_envs() -> None:
    """Plain deepcopy of a Gymnasium MuJoCo env rebuilds it from its constructor (EzPickle): a fresh state."""
    env = _env("Hopper-v5", seed=5)
    clone = clone_env(env.unwrapped)
    np.testing.assert_array_equal(clone.data.qpos, env.unwrapped.data.qpos)
    action = np.full(3, 0.3)
    assert clone.step(action)[1] == _real_mujoco(env, action[None], 1)[0][0]


def test_clone_env_of_a_rendered_mujoco_env_shares_the_renderer() -> None:
    """Once rendered, a MuJoCo env holds a GL context that deepcopy cannot copy: the clone shares the renderer."""
    env = gym.make("Reacher-v5", render_mode="rgb_array", width=32, height=32)
    env.reset(seed=0)
    assert env.render().shape == (32, 32, 3)
    ev = gym_simulator_for(env, 3)
    assert isinstance(ev, DeepCopySimulatorEvaluator)
    cand = _candidates(2, 3, 2)
    expected, _, _ = _real_mujoco(env, cand[1].double().numpy(), 1)
    torch.testing.assert_close(ev.rollout(cand).rewards[1], torch.tensor(expected, dtype=torch.float32))
    assert env.render().shape == (32, 32, 3)
    env.close()


def _real_pendulum(env: gym.Env, plan: np.ndarray) -> np.ndarray:
    u = env.unwrapped
    saved = (u.state.copy(), u.last_u)
    try:
        return np.array([u.step(a)[1] for a in np.clip(plan, -2.0, 2.0).astype(np.float32)])
    finally:
        u.state, u.last_u = saved


def test_pendulum_deep_copy_equals_real_steps() -> None:
    env = _env("Pendulum-v1", warmup=7)
    ev = gym_simulator_for(env, 5)
    assert isinstance(ev, DeepCopySimulatorEvaluator) and ev.shape == (5, 1)
    cand = _candidates(4, 5, 1, seed=3) * 2.0
    result = ev.rollout(cand)
    assert result.rewards.shape == (4, 5) and result.states.shape == (4, 5, 3)
    for i in range(4):
        expected = _real_pendulum(env, cand[i].double().numpy())
        torch.testing.assert_close(result.rewards[i], torch.tensor(expected, dtype=torch.float32), rtol=1e-5, atol=1e-5)
    repeated = DeepCopySimulatorEvaluator(env, 2, action_repeat=2).rollout(cand[:1, :2])
    expected = _real_pendulum(env, np.repeat(cand[0, :2].double().numpy(), 2, axis=0))
    torch.testing.assert_close(repeated.rewards[0], torch.tensor(expected.reshape(2, 2).sum(1), dtype=torch.float32))
    assert isinstance(gym_simulator_for(_env("Ant-v5", warmup=0), 2), GymSimulatorEvaluator)


class _Ender(gym.Env):
    """Terminates on the step where the running sum of actions passes 1; reward 1 per step."""

    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)

    def __init__(self) -> None:
        self.total = 0.0

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.total += float(action[0])
        return np.array([self.total]), 1.0, self.total > 1.0, False, {}


class _Uncopyable(_Ender):
    def __deepcopy__(self, memo: dict) -> Any:
        raise TypeError("holds an open socket\nsecond line")


def test_deep_copy_stops_at_terminated_and_refuses_uncopyable_envs() -> None:
    ev = DeepCopySimulatorEvaluator(_Ender(), 4)
    got = ev.rollout(torch.tensor([[[0.6], [0.6], [0.6], [0.6]], [[0.1], [0.1], [0.1], [0.1]]]))
    torch.testing.assert_close(got.rewards, torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]]))
    refusal = r"^cannot plan through .*_Uncopyable: .*TypeError: holds an open socket second line\)$"
    with pytest.raises(ValueError, match=refusal) as err:
        gym_simulator_for(_Uncopyable(), 3)
    assert "\n" not in str(err.value)


def test_action_wrappers_are_refused() -> None:
    env = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), np.float32(-1.0), np.float32(1.0))
    with pytest.raises(ValueError, match="wrappers change the action space"):
        gym_simulator_for(env, 3)


def test_cem_through_the_simulator_runs_half_cheetah() -> None:
    """PlaNet's "CEM + true simulator" row on HalfCheetah-v5: far above random actions (≈ −60 to 0 over 200 steps)."""
    env = gym.make("HalfCheetah-v5")
    env.reset(seed=0)
    h = 12
    ev = gym_simulator_for(env, h, nthread=2)
    low, high = torch.as_tensor(env.action_space.low), torch.as_tensor(env.action_space.high)
    opt = make_optimizer("cem", (h, 6), low=low, high=high, seed=0, population=100, elites=10, iterations=4)
    mpc = MPC(opt, warm_start=True)
    total = 0.0
    for _ in range(200):
        ev.capture(env)
        action = mpc.act(ev).numpy().astype(np.float64)
        total += env.step(action)[1]
    ev.close()
    assert total > 500.0, total  # 1207 with seed 0; random actions: −71


def test_run_mpc_and_the_sweep_plan_gym_tasks_through_the_true_simulator(tmp_path: Path) -> None:
    common = ["--model", "sim", "--episodes", 1, "--episode-steps", 30, "--preset", "tiny", "--rerun", "off"]
    for task in ("gym:Hopper-v5", "gym:Pendulum-v1"):  # the batched MuJoCo path and the deep-copy one
        out = tmp_path / task.replace(":", "-")
        r = run_script("run_mpc", "--task", task, *common, "--out", out)
        assert r.returncode == 0, r.stderr[-2000:]
        results = json.loads((out / "results.json").read_text())
        assert results["task"] == task and results["episode_steps"] == 30 and len(results["returns"]) == 1
    sweep = run_script("sweep", "--job", "run-mpc", "--task", "gym:Pendulum-v1", "--seed", 0, "--out",
                       tmp_path / "sweep", "--", *common)  # fmt: skip
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    assert (tmp_path / "sweep" / "gym:Pendulum-v1" / "cem" / "s0" / "results.json").is_file()
