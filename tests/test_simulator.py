"""The MuJoCo ground-truth evaluator: same returns as the real environment, exact batch rewards."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.envs import PLANET_TASKS, make_env
from planner.protocols import RolloutEvaluator
from world_model.sim.rewards import StateBatch, batch_reward, body_frames
from world_model.sim.simulator import SimulatorEvaluator


def _env(name: str, seed: int = 0, warmup: int = 3, **kw):
    """A reset env stepped ``warmup`` random decisions, so states are not the initial ones."""
    env = make_env(name, seed=seed, **kw)
    env.reset()
    rng = np.random.default_rng(seed)
    for _ in range(warmup):
        env.step(rng.uniform(env.action_low, env.action_high))
    return env


def _candidates(n: int, h: int, a: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, h, a, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize("name,repeat", [("cartpole-swingup", 8), ("cheetah-run", 4), ("walker-walk", 1)])
def test_return_equals_real_environment(name: str, repeat: int) -> None:
    env = _env(name, action_repeat=repeat)
    h = 5
    ev = SimulatorEvaluator.from_env(env.dm_env, h, env.action_repeat)
    assert isinstance(ev, RolloutEvaluator) and ev.shape == (h, env.action_shape[0])
    cand = _candidates(4, h, env.action_shape[0]) * 1.3  # some actions out of bounds: both clip them
    ev.capture(env.physics)
    result = ev.rollout(cand)
    assert result.returns.shape == (4,) and result.rewards.shape == (4, h) and result.returns.dtype == torch.float32
    per_step = []
    for action in cand[2].double().numpy():
        per_step.append(env.step(action)[1])
    torch.testing.assert_close(result.rewards[2], torch.tensor(per_step, dtype=torch.float32), rtol=1e-5, atol=1e-6)
    assert result.returns[2].item() == pytest.approx(sum(per_step), rel=1e-5, abs=1e-6)
    assert sum(per_step) > 0  # the comparison is not between zeros
    # The decision states are the environment's own.
    env_qpos = env.physics.data.qpos
    np.testing.assert_allclose(result.states[2, -1, : env_qpos.size].numpy(), env_qpos, rtol=1e-5, atol=1e-5)


def test_discount_weights_decisions() -> None:
    env = _env("cartpole-swingup")
    cand = _candidates(3, 4, 1)
    plain = SimulatorEvaluator.from_env(env.dm_env, 4, 8).rollout(cand)
    disc = SimulatorEvaluator.from_env(env.dm_env, 4, 8, discount=0.5).evaluate(cand)
    torch.testing.assert_close(disc, plain.rewards @ torch.tensor([1.0, 0.5, 0.25, 0.125]))


def _random_states(env, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """qpos, qvel, ctrl of ``count`` states near the env's trajectory, perturbed so rewards vary."""
    physics = env.physics
    qpos, qvel, ctrl = [], [], []
    for _ in range(count):
        env.step(rng.uniform(env.action_low, env.action_high))
        qpos.append(physics.data.qpos + rng.normal(0, 0.3, physics.model.nq))
        qvel.append(physics.data.qvel + rng.normal(0, 20, physics.model.nv))
        ctrl.append(rng.uniform(-1.2, 1.2, physics.model.nu))
    qpos, qvel, ctrl = np.array(qpos), np.array(qvel), np.array(ctrl)
    if env.task.startswith("ball_in_cup"):  # half the balls inside the cup, so the reward is not always 0
        m = physics.named.model
        qpos[::2, 2] = qpos[::2, 0] + rng.normal(0, 0.01, qpos[::2].shape[0])  # ball_x near cup_x
        cup_top = m.site_pos["target", "z"] + m.body_pos["cup", "z"] - m.body_pos["ball", "z"]
        qpos[::2, 3] = qpos[::2, 1] + cup_top + rng.normal(0, 0.01, qpos[::2].shape[0])
    if env.task.startswith("reacher"):  # move the target (in the model) onto the finger of state 0
        scratch = physics.copy(share_model=True)
        scratch.data.qpos[:] = qpos[0]
        scratch.forward()
        physics.named.model.geom_pos["target", :2] = scratch.named.data.geom_xpos["finger", :2]
    return qpos, qvel, ctrl


@pytest.mark.parametrize("name", PLANET_TASKS)
def test_vectorized_reward_equals_task_get_reward(name: str) -> None:
    env = _env(name, seed=1)
    physics, task = env.physics, env.dm_env.task
    reward = batch_reward(task, physics.model.ptr)
    assert reward is not None
    qpos, qvel, ctrl = _random_states(env, 40, np.random.default_rng(2))
    scratch = physics.copy(share_model=True)
    expected, sensors, xpos, xmat = [], [], [], []
    for i in range(len(qpos)):
        scratch.data.qpos[:], scratch.data.qvel[:], scratch.data.ctrl[:] = qpos[i], qvel[i], ctrl[i]
        scratch.forward()
        expected.append(task.get_reward(scratch))
        sensors.append(scratch.data.sensordata.copy())
        xpos.append(scratch.data.xpos.copy())
        xmat.append(scratch.data.xmat.reshape(-1, 3, 3).copy())
    batch = StateBatch(physics.model.ptr, qpos, qvel, ctrl, np.array(sensors))
    got = reward.fn(task, batch)
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-9, atol=1e-12)
    assert len(set(np.round(expected, 6))) > 1  # rewards vary over these states
    frames = body_frames(physics.model.ptr, qpos)
    np.testing.assert_allclose(frames[0], np.array(xpos), atol=1e-12)
    np.testing.assert_allclose(frames[1], np.array(xmat), atol=1e-12)


@pytest.mark.parametrize("name", PLANET_TASKS)
def test_vectorized_and_python_evaluators_agree(name: str) -> None:
    env = _env(name, seed=3)
    a = env.action_shape[0]
    vec = SimulatorEvaluator.from_env(env.dm_env, 3, env.action_repeat, rewards="vectorized")
    py = SimulatorEvaluator.from_env(env.dm_env, 3, env.action_repeat, rewards="python")
    assert (vec.reward_path, py.reward_path) == ("vectorized", "python")
    cand = _candidates(6, 3, a, seed=4)
    v, p = vec.rollout(cand), py.rollout(cand)
    torch.testing.assert_close(v.rewards, p.rewards, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(v.returns, p.returns, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ["reacher-easy", "cheetah-run"])
def test_batched_environments_line_up_with_their_own_candidates(name: str) -> None:
    envs = [_env(name, seed=s) for s in (0, 1, 2)]
    if name == "reacher-easy":  # each env's target (in its own model) onto its own finger: models must not mix
        for env in envs:
            named = env.physics.named
            named.model.geom_pos["target", :2] = named.data.geom_xpos["finger", :2]
    for k, env in enumerate(envs):  # and different dynamics in each model
        env.physics.model.actuator_gear[:, 0] *= 1 + k
    h, a = 4, envs[0].action_shape[0]
    ev = SimulatorEvaluator.from_env(envs[0].dm_env, h, envs[0].action_repeat)
    cand = torch.stack([_candidates(5, h, a, seed=10 + k) * 0.3 for k in range(3)])  # [E=3, N=5, H, A]
    ev.capture([e.physics for e in envs])
    batched = ev.rollout(cand)
    assert batched.returns.shape == (3, 5) and batched.rewards.shape == (3, 5, h)
    if name == "reacher-easy":
        assert (batched.returns > 0).all()  # each env scored against its own target
    for k, env in enumerate(envs):
        ev.capture(env.physics)
        torch.testing.assert_close(batched.returns[k], ev.evaluate(cand[k]), rtol=0, atol=0)
        torch.testing.assert_close(batched.states[k], ev.rollout(cand[k]).states, rtol=0, atol=0)
    assert not torch.allclose(batched.states[0], batched.states[1])  # the envs really differ


def test_shape_errors_name_the_shape() -> None:
    env = _env("cartpole-swingup", warmup=0)
    ev = SimulatorEvaluator.from_env(env.dm_env, 12, 8)
    with pytest.raises(ValueError, match=r"\[N, \*\[12, 1\]\].*got \[3, 11, 1\]"):
        ev.evaluate(torch.zeros(3, 11, 1))
    with pytest.raises(ValueError, match=r"E=2 environments but 1 state"):
        ev.evaluate(torch.zeros(2, 3, 12, 1))
    ev.capture([env.physics, env.physics])
    with pytest.raises(ValueError, match=r"2 environments captured.*got \[3, 12, 1\]"):
        ev.evaluate(torch.zeros(3, 12, 1))
    with pytest.raises(ValueError, match="no vectorized reward"):
        SimulatorEvaluator.from_env(_env("acrobot-swingup", warmup=0).dm_env, 2, 2, rewards="vectorized")


def test_environment_continues_identically_after_planning() -> None:
    planned, untouched = _env("cheetah-run", seed=5), _env("cheetah-run", seed=5)
    ev = SimulatorEvaluator.from_env(planned.dm_env, 6, 4)
    rng = np.random.default_rng(6)
    for _ in range(3):
        ev.capture(planned.physics)
        ev.evaluate(_candidates(20, 6, 6, seed=int(rng.integers(100))))
        py = SimulatorEvaluator.from_env(planned.dm_env, 1, 4, rewards="python")
        py.evaluate(_candidates(2, 1, 6))
        action = rng.uniform(-1, 1, 6)
        obs_a, rew_a, _ = planned.step(action)
        obs_b, rew_b, _ = untouched.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b


def test_divergence_and_nan_candidates_give_nan_returns() -> None:
    env = _env("cheetah-run", warmup=1)
    ev = SimulatorEvaluator.from_env(env.dm_env, 3, 4)
    cand = _candidates(3, 3, 6)
    cand[1, 2, 0] = float("nan")
    returns = ev.evaluate(cand)
    assert torch.isnan(returns[1]) and torch.isfinite(returns[[0, 2]]).all()
    blown = env.physics.copy(share_model=True)
    blown.data.qvel[:] = 1e11  # beyond MuJoCo's limit: the rollout stops / resets
    ev.capture(blown)
    assert torch.isnan(ev.evaluate(cand)).all()
