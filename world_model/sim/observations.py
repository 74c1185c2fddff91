"""The suite's observation functions per task, vectorized over a batch of MuJoCo states.

What a policy sees during a batched rollout (``policy_eval.SimulatorPolicyEvaluator``): for cartpole,
reacher, cheetah, ball_in_cup, walker and pendulum the task's ``get_observation`` computed for a whole
``StateBatch`` at once (checked against the task's own function in the tests); other tasks fall back
to ``flat_observation`` per state. Keyed by the task class, beside the per-task rewards in ``rewards``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from world_model.sim.rewards import StateBatch, supports_kinematics


def _obs_cartpole(s: StateBatch) -> np.ndarray:
    xmat = s.frames()[1][:, 2:]  # every pole
    angles = np.stack([xmat[:, :, 2, 2], xmat[:, :, 0, 2]], -1).reshape(len(s.qpos), -1)  # zz, xz per pole
    return np.concatenate([s.joint_qpos("slider")[:, None], angles, s.qvel], 1)


def _obs_reacher(s: StateBatch) -> np.ndarray:
    to_target = s.geom_xpos("target")[:, :2] - s.geom_xpos("finger")[:, :2]
    return np.concatenate([s.qpos, to_target, s.qvel], 1)


def _obs_cheetah(s: StateBatch) -> np.ndarray:
    return np.concatenate([s.qpos[:, 1:], s.qvel], 1)


def _obs_ball_in_cup(s: StateBatch) -> np.ndarray:
    return np.concatenate([s.qpos, s.qvel], 1)


def _obs_walker(s: StateBatch) -> np.ndarray:
    xmat = s.frames()[1][:, 1:]
    orient = np.stack([xmat[:, :, 0, 0], xmat[:, :, 0, 2]], -1).reshape(len(s.qpos), -1)  # xx, xz per body
    return np.concatenate([orient, s.xpos("torso")[:, 2:3], s.qvel], 1)


def _obs_pendulum(s: StateBatch) -> np.ndarray:
    pole = s.xmat("pole")
    return np.concatenate([pole[:, 2, 2:3], pole[:, 0, 2:3], s.qvel[:, :1]], 1)


#: Vectorized dm-control observations (flattened in the task's key order, as ``data.envs`` flattens
#: them) by task class; each mirrors its ``get_observation`` from qpos/qvel and kinematics alone.
OBSERVATIONS: dict[str, Callable[[StateBatch], np.ndarray]] = {
    "dm_control.suite.cartpole.Balance": _obs_cartpole,
    "dm_control.suite.reacher.Reacher": _obs_reacher,
    "dm_control.suite.cheetah.Cheetah": _obs_cheetah,
    "dm_control.suite.ball_in_cup.BallInCup": _obs_ball_in_cup,
    "dm_control.suite.walker.PlanarWalker": _obs_walker,
    "dm_control.suite.pendulum.SwingUp": _obs_pendulum,
}


def batch_observation(task: Any, model: mujoco.MjModel) -> Callable[[StateBatch], np.ndarray] | None:
    """The vectorized observation of ``task`` on ``model``, or None (use ``get_observation`` per state)."""
    cls = type(task)
    fn = OBSERVATIONS.get(f"{cls.__module__}.{cls.__qualname__}")
    return fn if fn is not None and supports_kinematics(model) else None


def flat_observation(task: Any, physics: Any) -> np.ndarray:
    """``task.get_observation(physics)`` flattened and concatenated in key order (float64)."""
    obs = task.get_observation(physics)
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])
