"""dm-control suite tasks by name, with PlaNet's action repeat, as proprio vectors or pixels.

``make_env("cartpole-swingup")`` gives an :class:`Env` whose ``step`` repeats one action
``action_repeat`` times and returns the summed reward. Conventions:

* Names are ``domain-task`` with the suite's own spelling inside each part (``finger-turn_easy``,
  ``point_mass-easy``, ``humanoid_CMU-run``); ``cup`` is an alias of ``ball_in_cup``.
* Episodes are counted in ENV steps (physics-control steps, default 1000 as in PlaNet), which must
  be a multiple of the repeat, so an episode has ``max_decisions = episode_steps // action_repeat``
  decisions. We count them ourselves (dm-control's own time limit is switched off); an episode
  also ends early when the task itself terminates (e.g. ``lqr``).
* Proprio observations are one float32 vector: the task's observation arrays flattened and
  concatenated in the task's own (OrderedDict) order, the order dm-control's ``flat_observation``
  uses; ``obs_keys`` records it. Pixels are uint8 ``[size, size, 3]`` HWC (default 64).
* Seeded: ``make_env(name, seed=s)`` seeds the task's initial-state randomness, so the same seed
  and the same actions give identical episodes; ``reset(seed=k)`` reseeds it for one episode.
* Actions must have ``action_shape`` and be finite; they are clipped to the bounds.
* After each ``step`` the env says why an episode ended: ``terminated`` when the task itself ended
  it (``ts.last()`` with discount 0, e.g. ``lqr``), ``truncated`` when our step cap (or a task's
  end with a nonzero discount) did; both False before the end.

Gymnasium tasks are ``gym:ENV_ID`` or ``gym:MODULE:ENV_ID`` (``data.gym_envs.GymEnv``, the same
interface; action repeat 1); ``make_env``, ``resolve_task`` and ``default_action_repeat`` accept them.

dm_control is imported lazily (importing this module is cheap), and with ``MUJOCO_GL=egl`` unless
the caller chose a backend: without it dm-control picks GLFW, which needs an X display.
"""

from __future__ import annotations

import difflib
import os
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from data.gym_envs import GymEnv

# PlaNet's per-domain action repeats; every other domain uses DEFAULT_ACTION_REPEAT.
ACTION_REPEAT: dict[str, int] = {
    "cartpole": 8,
    "reacher": 4,
    "cheetah": 4,
    "finger": 2,
    "ball_in_cup": 4,
    "walker": 2,
}
DEFAULT_ACTION_REPEAT = 2
#: PlaNet's six benchmark tasks, in its tables' order (the six-task grid and the tests over it use this).
PLANET_TASKS = ("cartpole-swingup", "reacher-easy", "cheetah-run", "finger-spin", "ball_in_cup-catch", "walker-walk")
ALIASES: dict[str, str] = {"cup": "ball_in_cup"}
DEFAULT_EPISODE_STEPS = 1000
# Dreamer/PlaNet render quadruped from camera 2 (camera 0 loses the body); every other domain from 0.
DEFAULT_CAMERA: dict[str, int] = {"quadruped": 2}
GYM_PREFIX = "gym:"
GYM_ACTION_REPEAT = 1  # a Gymnasium env's frame skip is already inside its step


class UnknownTaskError(ValueError):
    """A task name that is not in the dm-control suite (or not a registered Gymnasium id); the message
    lists the closest names."""


class RenderError(RuntimeError):
    """Pixels were asked for where MuJoCo cannot render (no usable OpenGL backend)."""


def _suite() -> Any:
    """Import ``dm_control.suite`` on first use, turning a broken GL backend into a RenderError."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        from dm_control import suite
    except ModuleNotFoundError as e:
        if (e.name or "").startswith("dm_control"):
            raise
        raise _backend_error(e) from None
    except Exception as e:  # dm-control sets up the GL backend named by MUJOCO_GL at import time
        raise _backend_error(e) from None
    return suite


def _backend_error(e: Exception) -> RenderError:
    return RenderError(
        f"dm_control could not load the OpenGL backend MUJOCO_GL={os.environ['MUJOCO_GL']!r} "
        f"({type(e).__name__}: {e}); use MUJOCO_GL=egl (or osmesa with libosmesa6 installed)"
    )


@cache
def _task_names() -> tuple[str, ...]:
    return tuple(f"{d}-{t}" for d, t in _suite().ALL_TASKS)


def task_names() -> list[str]:
    """Every dm-control suite task as ``domain-task``, in the suite's order."""
    return list(_task_names())


def resolve_task(name: str) -> tuple[str, str]:
    """``"cup-catch"`` -> ``("ball_in_cup", "catch")``; UnknownTaskError lists the closest names.

    A Gymnasium name is checked (its module imported, its id looked up, its env built once to check its
    spaces: a ValueError for one ``GymEnv`` refuses) and gives ``("gym", REST)``:
    ``"gym:Hopper-v5"`` -> ``("gym", "Hopper-v5")``, ``"gym:mod:Toy-v0"`` -> ``("gym", "mod:Toy-v0")``.
    """
    if str(name).startswith(GYM_PREFIX):
        from data.gym_envs import check

        check(str(name))  # the id, its module and its spaces, so a script refuses it before any work
        return "gym", str(name)[len(GYM_PREFIX) :]
    domain, sep, task = str(name).partition("-")
    domain = ALIASES.get(domain, domain)
    canonical = f"{domain}-{task}"
    names = task_names()
    if sep and canonical in names:
        return domain, task
    choices = names + [f"{a}-{n.partition('-')[2]}" for a, d in ALIASES.items() for n in names if n.startswith(d + "-")]
    close = difflib.get_close_matches(str(name), choices, n=5, cutoff=0.5)
    if not close:  # nothing similar overall: offer the tasks of the domain, if the domain is known
        close = [n for n in names if n.partition("-")[0] == domain][:5]
    if close:
        hint = f"closest: {', '.join(close)}"
    else:
        domains = sorted({*(n.partition("-")[0] for n in names), *ALIASES})
        hint = f"no close match; names are domain-task with domain one of: {', '.join(domains)}"
    raise UnknownTaskError(f"unknown task {name!r}; {hint}")


def default_action_repeat(name: str) -> int:
    """PlaNet's action repeat for a task name (``DEFAULT_ACTION_REPEAT`` for unlisted domains; 1 for Gymnasium)."""
    if str(name).startswith(GYM_PREFIX):
        resolve_task(name)
        return GYM_ACTION_REPEAT
    return ACTION_REPEAT.get(resolve_task(name)[0], DEFAULT_ACTION_REPEAT)


def _check_positive_int(what: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{what} must be a positive integer, got {value!r}")
    return int(value)


def checked_action(env: Any, action: np.ndarray) -> np.ndarray:
    """``action`` as float64 clipped to ``env``'s bounds; ValueError for a wrong shape or a non-finite entry."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != env.action_shape:
        raise ValueError(f"{env.task}: action must have shape {list(env.action_shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{env.task}: action must be finite, got {a.tolist()}")
    return np.clip(a, env.action_low, env.action_high)


class Env:
    """One dm-control task behind a small API: ``reset() -> obs``, ``step(action) -> (obs, reward, done)``.

    Build it with :func:`make_env`. ``physics`` and ``dm_env`` expose the underlying dm-control
    objects (the MuJoCo evaluator needs the physics); stepping ``dm_env`` directly bypasses this
    wrapper's counting, so don't mix the two within an episode.
    """

    def __init__(
        self,
        domain: str,
        task: str,
        *,
        seed: int,
        action_repeat: int,
        pixels: bool,
        episode_steps: int,
        size: int,
        camera: int | None,
    ) -> None:
        self.task = f"{domain}-{task}"
        self.seed = int(seed)
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        self.max_decisions = episode_steps // action_repeat
        self.size = size
        self.camera = DEFAULT_CAMERA.get(domain, 0) if camera is None else int(camera)
        self.obs_kind = "pixels" if pixels else "proprio"
        # Our own step count decides the episode's end, so dm-control's time limit is switched off.
        self._env = _suite().load(domain, task, task_kwargs={"random": self.seed, "time_limit": float("inf")})
        spec = self._env.action_spec()
        self.action_shape: tuple[int, ...] = tuple(spec.shape)
        self.action_low = np.broadcast_to(spec.minimum, spec.shape).astype(np.float32)
        self.action_high = np.broadcast_to(spec.maximum, spec.shape).astype(np.float32)
        self.obs_keys: tuple[str, ...] = tuple(self._env.observation_spec().keys())
        if pixels:
            self.obs_shape: tuple[int, ...] = (size, size, 3)
            self.render(size, self.camera)  # fail now, with a clear error, rather than mid-episode
        else:
            spec_obs = self._env.observation_spec()
            self.obs_shape = (sum(int(np.prod(s.shape)) for s in spec_obs.values()),)
        self._steps: int | None = None  # env steps taken this episode; None before reset / after done
        self.terminated = False  # the last step ended the episode by the task's own termination
        self.truncated = False  # the last step ended it at the step cap

    @property
    def physics(self) -> Any:
        """The dm-control ``Physics`` of this env (its ``model.ptr`` / ``data.ptr`` are MuJoCo's)."""
        return self._env.physics

    @property
    def dm_env(self) -> Any:
        """The underlying dm_control ``Environment``."""
        return self._env

    def control_timestep(self) -> float:
        """Seconds of simulated time per env step (the dm-control environment's own)."""
        return float(self._env.control_timestep())

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode and return its first observation; ``seed`` reseeds the initial state."""
        if seed is not None:
            self._env.task.random.seed(int(seed))  # the task's RandomState draws the initial state
        ts = self._env.reset()
        self._steps = 0
        self.terminated = self.truncated = False
        return self._observe(ts)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Apply ``action`` (clipped to bounds) for ``action_repeat`` env steps; reward is their sum."""
        if self._steps is None:
            raise RuntimeError(f"{self.task}: call reset() before step() (and after an episode is done)")
        a = checked_action(self, action)
        reward = 0.0
        last = False
        for _ in range(self.action_repeat):
            ts = self._env.step(a)
            reward += float(ts.reward or 0.0)
            self._steps += 1
            if ts.last():  # the task terminated by itself
                last = True
                break
        done = last or self._steps >= self.episode_steps
        self.terminated = last and ts.discount is not None and float(ts.discount) == 0.0
        self.truncated = done and not self.terminated
        obs = self._observe(ts)
        if done:
            self._steps = None
        return obs, reward, done

    def render(self, size: int = 64, camera: int | None = None) -> np.ndarray:
        """The current frame, uint8 ``[size, size, 3]``; RenderError where MuJoCo cannot render."""
        camera = self.camera if camera is None else int(camera)
        try:
            frame = self._env.physics.render(height=size, width=size, camera_id=camera)
        except Exception as e:  # the GL backend fails with assorted errors (RuntimeError, GLError, ...)
            gl = os.environ.get("MUJOCO_GL", "")
            raise RenderError(
                f"cannot render {self.task} (MUJOCO_GL={gl!r}): {type(e).__name__}: {e}; "
                "pixels need an OpenGL backend: MUJOCO_GL=egl (Mesa or a GPU) or osmesa"
            ) from None
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def _observe(self, ts: Any) -> np.ndarray:
        if self.obs_kind == "pixels":
            return self.render(self.size, self.camera)
        parts = [np.asarray(ts.observation[k], dtype=np.float32).ravel() for k in self.obs_keys]
        return np.concatenate(parts)

    def __repr__(self) -> str:
        return (
            f"Env({self.task!r}, seed={self.seed}, action_repeat={self.action_repeat}, obs_kind={self.obs_kind!r}, "
            f"obs_shape={self.obs_shape}, action_shape={self.action_shape}, max_decisions={self.max_decisions})"
        )


def make_env(
    name: str,
    *,
    seed: int = 0,
    action_repeat: int | None = None,
    pixels: bool = False,
    episode_steps: int | None = None,
    size: int = 64,
    camera: int | None = None,
) -> Env | GymEnv:
    """Build task ``name`` (``domain-task``) with PlaNet's action repeat unless ``action_repeat`` is given.

    ``episode_steps`` counts env steps (default 1000) and must be a positive multiple of the repeat.
    ``pixels=True`` observes ``[size, size, 3]`` uint8 frames from ``camera`` (default: 0, quadruped 2).

    ``gym:ENV_ID`` / ``gym:MODULE:ENV_ID`` builds a ``data.gym_envs.GymEnv``: action repeat 1 unless given,
    ``episode_steps`` by default the id's ``max_episode_steps`` (else 1000), proprio only.
    """
    gym = str(name).startswith(GYM_PREFIX)
    if gym:
        from data import gym_envs

        gym_envs.resolve(str(name))
        if pixels:
            raise ValueError(f"task {name!r}: Gymnasium tasks are proprio only; pixels are not supported")
        if camera is not None:
            raise ValueError(f"task {name!r}: a camera cannot be chosen for a Gymnasium env, got camera={camera!r}")
        domain = task = ""
        default_repeat, default_steps = GYM_ACTION_REPEAT, gym_envs.default_episode_steps(str(name))
    else:
        domain, task = resolve_task(name)
        default_repeat, default_steps = ACTION_REPEAT.get(domain, DEFAULT_ACTION_REPEAT), DEFAULT_EPISODE_STEPS
    repeat = _check_positive_int("action_repeat", default_repeat if action_repeat is None else action_repeat)
    steps = _check_positive_int("episode_steps", default_steps if episode_steps is None else episode_steps)
    if steps % repeat:
        lo, hi = steps // repeat * repeat, (steps // repeat + 1) * repeat
        options = f"{lo} or {hi}" if lo else f"{hi}"
        raise ValueError(f"episode_steps ({steps}) must be a multiple of the action repeat ({repeat}), e.g. {options}")
    size = _check_positive_int("size", size)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if gym:
        return gym_envs.GymEnv(str(name), seed=int(seed), action_repeat=repeat, episode_steps=steps, size=size)
    return Env(
        domain, task, seed=int(seed), action_repeat=repeat, pixels=pixels, episode_steps=steps, size=size, camera=camera
    )
