"""dm-control task rewards computed for a whole batch of MuJoCo states at once.

dm-control's ``task.get_reward(physics)`` reads one state through ``physics.named`` accessors and
costs ~155 µs per call, far more than simulating the state. Here the same formulas run in numpy
over ``[B]`` states: :class:`StateBatch` supplies what the accessors read (``qpos``, ``qvel``,
``ctrl``, ``sensordata``, and body / site / geom frames from a vectorized forward kinematics of
hinge and slide joints), and :data:`REWARDS` maps a dm-control task class to its reward. Each
function mirrors its task's ``get_reward`` term by term, reading the task's own constants, so the
two agree to float rounding (tests/test_simulator.py checks that on random states).

Sensor values must be those of the state itself (position and velocity stage), as dm-control's
``physics.step`` leaves them; the simulator evaluator takes them from the rollout one step late.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import mujoco
import numpy as np
from dm_control.utils.rewards import tolerance

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


def supports_kinematics(model: mujoco.MjModel) -> bool:
    """Whether :func:`body_frames` can handle ``model`` (hinge and slide joints only, no mocap bodies)."""
    return bool(np.isin(model.jnt_type, (_HINGE, _SLIDE)).all() and (model.body_mocapid < 0).all())


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """A unit quaternion ``(w, x, y, z)`` as a 3×3 rotation matrix."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations ``[B, 3, 3]`` by ``angle [B]`` about the unit ``axis [3]`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def body_frames(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``[B, nbody, 3]`` and orientations ``[B, nbody, 3, 3]`` of every body.

    The batched equivalent of ``mj_kinematics`` for models with hinge and slide joints: each body is
    placed in its parent's frame, then its joints are applied in order (a hinge rotates about its
    anchor, a slide translates along its axis), relative to ``qpos0`` as MuJoCo does.
    """
    if not supports_kinematics(model):
        raise NotImplementedError("vectorized kinematics supports only hinge and slide joints without mocap bodies")
    b = qpos.shape[0]
    xpos = np.zeros((b, model.nbody, 3))
    xmat = np.zeros((b, model.nbody, 3, 3))
    xmat[:, 0] = np.eye(3)
    for body in range(1, model.nbody):
        parent = model.body_parentid[body]
        pos = xpos[:, parent] + xmat[:, parent] @ model.body_pos[body]
        rot = xmat[:, parent] @ _quat_to_mat(model.body_quat[body])
        start = model.body_jntadr[body]
        for j in range(start, start + model.body_jntnum[body]):
            q = qpos[:, model.jnt_qposadr[j]] - model.qpos0[model.jnt_qposadr[j]]
            if model.jnt_type[j] == _SLIDE:
                pos = pos + (rot @ model.jnt_axis[j]) * q[:, None]
            else:  # hinge: rotate about the anchor, which stays put
                anchor = pos + rot @ model.jnt_pos[j]
                rot = rot @ _axis_rotation(model.jnt_axis[j], q)
                pos = anchor - rot @ model.jnt_pos[j]
        xpos[:, body], xmat[:, body] = pos, rot
    return xpos, xmat


@dataclass
class StateBatch:
    """``B`` MuJoCo states of one model, with what dm-control's named accessors would read from each.

    Arrays are batch first: ``qpos [B, nq]``, ``qvel [B, nv]``, ``ctrl [B, nu]`` (the control
    applied during the step that led to the state), ``sensordata [B, nsensordata]`` (or ``None``
    when the reward needs no sensors).
    """

    model: mujoco.MjModel
    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    sensordata: np.ndarray | None = None
    _frames: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(self.model, kind, name)
        if i < 0:
            raise KeyError(f"model has no {kind.name[6:].lower()} named {name!r}")
        return i

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """Body positions ``[B, nbody, 3]`` and orientations ``[B, nbody, 3, 3]`` (computed once)."""
        if self._frames is None:
            self._frames = body_frames(self.model, self.qpos)
        return self._frames

    def xpos(self, body: str) -> np.ndarray:
        """``named.data.xpos[body]`` for every state, ``[B, 3]``."""
        return self.frames()[0][:, self._id(mujoco.mjtObj.mjOBJ_BODY, body)]

    def xmat(self, body: str) -> np.ndarray:
        """``named.data.xmat[body]`` as ``[B, 3, 3]``."""
        return self.frames()[1][:, self._id(mujoco.mjtObj.mjOBJ_BODY, body)]

    def _attached(self, pos: np.ndarray, body: int) -> np.ndarray:
        xpos, xmat = self.frames()
        return xpos[:, body] + xmat[:, body] @ pos

    def site_xpos(self, site: str) -> np.ndarray:
        """``named.data.site_xpos[site]``, ``[B, 3]`` (the model's current ``site_pos``)."""
        i = self._id(mujoco.mjtObj.mjOBJ_SITE, site)
        return self._attached(self.model.site_pos[i], self.model.site_bodyid[i])

    def geom_xpos(self, geom: str) -> np.ndarray:
        """``named.data.geom_xpos[geom]``, ``[B, 3]`` (the model's current ``geom_pos``)."""
        i = self._id(mujoco.mjtObj.mjOBJ_GEOM, geom)
        return self._attached(self.model.geom_pos[i], self.model.geom_bodyid[i])

    def joint_qpos(self, joint: str) -> np.ndarray:
        """``named.data.qpos[joint]`` for a one-coordinate joint, ``[B]``."""
        return self.qpos[:, self.model.jnt_qposadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, joint)]]

    def sensor(self, name: str) -> np.ndarray:
        """``named.data.sensordata[name]``, ``[B, dim]``."""
        if self.sensordata is None:
            raise ValueError("this StateBatch carries no sensordata")
        i = self._id(mujoco.mjtObj.mjOBJ_SENSOR, name)
        adr, dim = self.model.sensor_adr[i], self.model.sensor_dim[i]
        return self.sensordata[:, adr : adr + dim]


def _suite_module(task: Any) -> ModuleType:
    """The dm-control suite module a task class is defined in (for its reward constants)."""
    return sys.modules[type(task).__module__]


def _cartpole(task: Any, s: StateBatch) -> np.ndarray:
    cos = s.frames()[1][:, 2:, 2, 2]  # xmat[2:, 'zz']: every pole
    cart = s.joint_qpos("slider")
    if task._sparse:
        return tolerance(cart, task._CART_RANGE) * tolerance(cos, task._ANGLE_COSINE_RANGE).prod(axis=1)
    upright = (cos + 1) / 2
    centered = (1 + tolerance(cart, margin=2)) / 2
    small_control = (4 + tolerance(s.ctrl[:, 0], margin=1, value_at_margin=0, sigmoid="quadratic")) / 5
    small_velocity = (1 + tolerance(s.qvel[:, 1:], margin=5).min(axis=1)) / 2
    return upright.mean(axis=1) * small_control * small_velocity * centered


def _reacher(task: Any, s: StateBatch) -> np.ndarray:
    m = s.model
    radii = sum(m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g), 0] for g in ("target", "finger"))
    dist = np.linalg.norm(s.geom_xpos("target")[:, :2] - s.geom_xpos("finger")[:, :2], axis=1)
    return tolerance(dist, (0, radii))


def _cheetah(task: Any, s: StateBatch) -> np.ndarray:
    run = _suite_module(task)._RUN_SPEED
    speed = s.sensor("torso_subtreelinvel")[:, 0]
    return tolerance(speed, bounds=(run, float("inf")), margin=run, value_at_margin=0, sigmoid="linear")


def _finger_spin(task: Any, s: StateBatch) -> np.ndarray:
    return (s.sensor("hinge_velocity")[:, 0] <= -_suite_module(task)._SPIN_VELOCITY).astype(np.float64)


def _ball_in_cup(task: Any, s: StateBatch) -> np.ndarray:
    m = s.model
    target_size = m.site_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "target"), [0, 2]]
    ball_size = m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball"), 0]
    ball_to_target = np.abs(s.site_xpos("target")[:, [0, 2]] - s.xpos("ball")[:, [0, 2]])
    return (ball_to_target < target_size - ball_size).all(axis=1).astype(np.float64)


def _walker(task: Any, s: StateBatch) -> np.ndarray:
    stand_height = _suite_module(task)._STAND_HEIGHT
    standing = tolerance(s.xpos("torso")[:, 2], bounds=(stand_height, float("inf")), margin=stand_height / 2)
    upright = (1 + s.xmat("torso")[:, 2, 2]) / 2
    stand_reward = (3 * standing + upright) / 4
    if task._move_speed == 0:
        return stand_reward
    move_reward = tolerance(
        s.sensor("torso_subtreelinvel")[:, 0],
        bounds=(task._move_speed, float("inf")),
        margin=task._move_speed / 2,
        value_at_margin=0.5,
        sigmoid="linear",
    )
    return stand_reward * (5 * move_reward + 1) / 6


@dataclass(frozen=True)
class BatchReward:
    """A task's reward over a :class:`StateBatch`."""

    fn: Callable[[Any, StateBatch], np.ndarray]
    """``fn(task, states) -> [B]`` rewards, float64."""
    needs_sensors: bool
    """Whether ``fn`` reads ``sensordata`` (the evaluator then simulates one extra step to get it)."""


#: Vectorized rewards by dm-control task class (``module.qualname``); exact class match only, since a
#: subclass may change ``get_reward``.
REWARDS: dict[str, BatchReward] = {
    "dm_control.suite.cartpole.Balance": BatchReward(_cartpole, needs_sensors=False),
    "dm_control.suite.reacher.Reacher": BatchReward(_reacher, needs_sensors=False),
    "dm_control.suite.cheetah.Cheetah": BatchReward(_cheetah, needs_sensors=True),
    "dm_control.suite.finger.Spin": BatchReward(_finger_spin, needs_sensors=True),
    "dm_control.suite.ball_in_cup.BallInCup": BatchReward(_ball_in_cup, needs_sensors=False),
    "dm_control.suite.walker.PlanarWalker": BatchReward(_walker, needs_sensors=True),
}


def batch_reward(task: Any, model: mujoco.MjModel) -> BatchReward | None:
    """The vectorized reward for ``task`` on ``model``, or None when there is none (use ``get_reward``)."""
    cls = type(task)
    reward = REWARDS.get(f"{cls.__module__}.{cls.__qualname__}")
    if reward is None or not supports_kinematics(model):
        return None
    return reward
