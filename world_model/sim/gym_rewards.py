"""Gymnasium MuJoCo v5 rewards and health terminations, computed for a whole batch of env steps at once.

Each function mirrors its env's ``step`` / ``_get_rew`` / ``is_healthy`` term by term (same operations in
the same order, so the two agree to float rounding) and reads the env's own attributes
(``_forward_reward_weight``, ``_ctrl_cost_weight``, ``_healthy_reward``, ``_healthy_z_range``, ...), so
non-default keyword arguments given to ``gymnasium.make`` are honoured. :data:`GYM_REWARDS` maps the
fully qualified class name of an unwrapped env (no gymnasium import needed here) to its reward.

A :class:`StepBatch` holds ``[B, T]`` env steps (``B`` candidates, ``T`` env steps each). Every reward
but Ant's reads only generalized positions and velocities, which ``mujoco.rollout`` returns. Ant's reads
two quantities that are *derived* during the step's last ``mj_step`` (``data.body(main_body).xpos``, which
with the RK4 integrator is the forward kinematics of RK4's last stage, not of the final state, and
``cfrc_ext`` from ``mj_rnePostConstraint``): the evaluator recomputes them by replaying that last physics
step (``needs_last_step``); see :mod:`world_model.sim.gym_simulator`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class StepBatch:
    """What the rewards of ``[B, T]`` env steps read; arrays are float64."""

    qpos: np.ndarray
    """``[B, T, nq]`` generalized positions after each env step."""
    qvel: np.ndarray
    """``[B, T, nv]`` generalized velocities after each env step."""
    qpos_before: np.ndarray
    """``[B, T, nq]`` generalized positions before each env step (the previous step's, or the captured state's)."""
    action: np.ndarray
    """``[B, T, A]`` the action of each env step (already clipped to the action space)."""
    dt: float
    """The env's ``dt``: ``model.opt.timestep * frame_skip``."""
    body_xy: np.ndarray | None = None
    """``[B, T, 2]`` ``data.body(main_body).xpos[:2]`` as the env leaves it after each step (Ant only)."""
    body_xy_before: np.ndarray | None = None
    """``[B, T, 2]`` the same before each step (Ant only)."""
    cfrc_ext: np.ndarray | None = None
    """``[B, T, nbody, 6]`` ``data.cfrc_ext`` after each step (Ant only)."""


RewardFn = Callable[[Any, StepBatch], tuple[np.ndarray, np.ndarray | None]]
"""``fn(env, batch) -> (reward [B, T], healthy [B, T] or None)``; ``env`` is the unwrapped Gymnasium env."""


@dataclass(frozen=True)
class GymReward:
    """One env's batch reward."""

    fn: RewardFn
    needs_last_step: bool = False
    """Whether it reads ``body_xy`` / ``body_xy_before`` / ``cfrc_ext`` (derived quantities of the last ``mj_step``)."""


def _ctrl_cost(env: Any, action: np.ndarray) -> np.ndarray:
    """``control_cost``: ``_ctrl_cost_weight * sum(action²)`` per step."""
    return env._ctrl_cost_weight * np.sum(np.square(action), axis=-1)


def _x_velocity(batch: StepBatch) -> np.ndarray:
    return (batch.qpos[..., 0] - batch.qpos_before[..., 0]) / batch.dt


def _in_open(x: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """``low < x < high`` elementwise, as the v5 health checks write it."""
    low, high = bounds
    return np.logical_and(low < x, x < high)


def half_cheetah(env: Any, batch: StepBatch) -> tuple[np.ndarray, None]:
    """HalfCheetah-v5: ``forward_reward_weight · x_velocity − ctrl_cost``; never terminates."""
    forward = env._forward_reward_weight * _x_velocity(batch)
    return forward - _ctrl_cost(env, batch.action), None


def swimmer(env: Any, batch: StepBatch) -> tuple[np.ndarray, None]:
    """Swimmer-v5: the same as HalfCheetah with x from ``qpos[0]``; never terminates."""
    forward = env._forward_reward_weight * _x_velocity(batch)
    return forward - _ctrl_cost(env, batch.action), None


def _walker_reward(env: Any, batch: StepBatch, healthy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hopper / Walker2d: ``(forward + healthy · healthy_reward) − ctrl_cost``."""
    forward = env._forward_reward_weight * _x_velocity(batch)
    rewards = forward + healthy * env._healthy_reward
    return rewards - _ctrl_cost(env, batch.action), healthy


def hopper(env: Any, batch: StepBatch) -> tuple[np.ndarray, np.ndarray]:
    """Hopper-v5: healthy while ``state_vector()[2:]``, z = ``qpos[1]``, angle = ``qpos[2]`` are in open ranges."""
    z, angle = batch.qpos[..., 1], batch.qpos[..., 2]
    state = np.concatenate([batch.qpos, batch.qvel], axis=-1)[..., 2:]
    healthy_state = np.all(_in_open(state, env._healthy_state_range), axis=-1)
    healthy = healthy_state & _in_open(z, env._healthy_z_range) & _in_open(angle, env._healthy_angle_range)
    return _walker_reward(env, batch, healthy)


def walker2d(env: Any, batch: StepBatch) -> tuple[np.ndarray, np.ndarray]:
    """Walker2d-v5: healthy while z = ``qpos[1]`` and angle = ``qpos[2]`` are in their open ranges."""
    z, angle = batch.qpos[..., 1], batch.qpos[..., 2]
    healthy = _in_open(z, env._healthy_z_range) & _in_open(angle, env._healthy_angle_range)
    return _walker_reward(env, batch, healthy)


def ant(env: Any, batch: StepBatch) -> tuple[np.ndarray, np.ndarray]:
    """Ant-v5: ``(x_velocity · w + healthy · healthy_reward) − (ctrl_cost + contact_cost)``.

    x velocity is that of ``data.body(main_body).xpos``; the contact cost is
    ``contact_cost_weight · Σ clip(cfrc_ext, contact_force_range)²`` over every body; healthy while the state
    is finite and ``qpos[2]`` is in the *closed* ``healthy_z_range``.
    """
    if batch.body_xy is None or batch.body_xy_before is None or batch.cfrc_ext is None:
        raise ValueError("the Ant reward needs body_xy, body_xy_before and cfrc_ext")
    x_velocity = (batch.body_xy[..., 0] - batch.body_xy_before[..., 0]) / batch.dt
    forward = x_velocity * env._forward_reward_weight
    low, high = env._healthy_z_range
    z = batch.qpos[..., 2]
    finite = np.isfinite(batch.qpos).all(axis=-1) & np.isfinite(batch.qvel).all(axis=-1)
    healthy = finite & (low <= z) & (z <= high)
    rewards = forward + healthy * env._healthy_reward
    lo, hi = env._contact_force_range
    contact = env._contact_cost_weight * np.sum(np.square(np.clip(batch.cfrc_ext, lo, hi)), axis=(-2, -1))
    costs = _ctrl_cost(env, batch.action) + contact
    return rewards - costs, healthy


_PREFIX = "gymnasium.envs.mujoco."
GYM_REWARDS: dict[str, GymReward] = {
    _PREFIX + "half_cheetah_v5.HalfCheetahEnv": GymReward(half_cheetah),
    _PREFIX + "hopper_v5.HopperEnv": GymReward(hopper),
    _PREFIX + "walker2d_v5.Walker2dEnv": GymReward(walker2d),
    _PREFIX + "ant_v5.AntEnv": GymReward(ant, needs_last_step=True),
    _PREFIX + "swimmer_v5.SwimmerEnv": GymReward(swimmer),
}
"""Batch reward by the unwrapped env's ``f"{type.__module__}.{type.__qualname__}"`` (exact class: a subclass
may change ``step``, so it is not matched)."""


def class_name(env: Any) -> str:
    """The key of :data:`GYM_REWARDS` for an unwrapped env."""
    return f"{type(env).__module__}.{type(env).__qualname__}"


def gym_reward(env: Any) -> GymReward | None:
    """The batch reward of an (unwrapped) Gymnasium env, or None when it has none."""
    return GYM_REWARDS.get(class_name(env))
