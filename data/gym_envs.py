"""Gymnasium tasks by name behind ``data.envs.Env``'s interface, for episodes that end by themselves.

``make_env("gym:Hopper-v5")`` (through :func:`data.envs.make_env`) gives a :class:`GymEnv`; a user's own
registered env is ``gym:MODULE:ENV_ID``: ``MODULE`` is imported first (its import registers the id), then
the id is made. Conventions, the same as the dm-control ``Env``'s where they can be:

* The task name kept in ``task`` (and so in a dataset's ``TaskSpec``) is the full ``gym:...`` string.
* Action repeat 1 by default: the env's own frame skip is already inside one Gymnasium step. Episodes
  are counted in env steps, capped at ``episode_steps`` (default: the id's ``max_episode_steps``, else
  1000). Gymnasium's own ``TimeLimit`` is left out and we count the steps ourselves, so the cap is ours.
* After each ``step`` the env says why an episode ended: ``terminated`` (the env's own termination,
  e.g. Hopper fell over) or ``truncated`` (the step cap, or the env's own truncation).
* Observations are one float32 vector: a Box flattened, a Dict / Tuple (any composite) space through
  ``gymnasium.spaces.utils.flatten``. Image observations are refused; so are action spaces other than
  a bounded Box (finite low and high), since the planners search a box.
* Seeded: ``make_env(name, seed=s)`` seeds the first ``reset()``; ``reset(seed=k)`` reseeds; a
  ``reset()`` without a seed continues the env's own stream, so the same seed and the same actions give
  identical episodes.

Gymnasium is imported lazily (it is the optional ``gym`` extra): importing this module is cheap.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
from typing import Any

import numpy as np

from data.envs import RenderError, UnknownTaskError, checked_action

PREFIX = "gym:"
DEFAULT_GYM_EPISODE_STEPS = 1000  # for ids registered without max_episode_steps


class MissingExtraError(ValueError):
    """Gymnasium is not installed (the ``gym`` extra)."""


def is_gym_task(name: object) -> bool:
    """Whether ``name`` names a Gymnasium task (``gym:ENV_ID`` or ``gym:MODULE:ENV_ID``)."""
    return isinstance(name, str) and name.startswith(PREFIX)


def _gymnasium(name: str) -> Any:
    try:
        import gymnasium
    except ModuleNotFoundError as e:
        if (e.name or "").partition(".")[0] != "gymnasium":
            raise
        raise MissingExtraError(f"task {name!r} needs the gym extra: pip install -e '.[gym]'") from None
    return gymnasium


def parse(name: str) -> tuple[str | None, str]:
    """``"gym:Hopper-v5"`` -> ``(None, "Hopper-v5")``; ``"gym:pkg.mod:Toy-v0"`` -> ``("pkg.mod", "Toy-v0")``."""
    if not is_gym_task(name):
        raise UnknownTaskError(f"not a Gymnasium task name {name!r}; expected gym:ENV_ID or gym:MODULE:ENV_ID")
    rest = name[len(PREFIX) :]
    module, sep, env_id = rest.partition(":")
    if not sep:
        module, env_id = "", rest
    if (sep and not module) or not env_id:
        raise UnknownTaskError(f"malformed Gymnasium task name {name!r}; expected gym:ENV_ID or gym:MODULE:ENV_ID")
    return module or None, env_id


def resolve(name: str) -> Any:
    """The registered ``EnvSpec`` of ``name``, importing its module first; UnknownTaskError lists the closest ids."""
    module, env_id = parse(name)
    gymnasium = _gymnasium(name)
    if module is not None:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            missing = e.name or module
            if module == missing or module.startswith(missing + "."):
                raise UnknownTaskError(f"unknown task {name!r}: cannot import module {module!r} ({e})") from None
            raise ValueError(f"task {name!r}: importing module {module!r} failed: {type(e).__name__}: {e}") from None
        except Exception as e:  # the user's module is arbitrary code
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else ""
            raise ValueError(f"task {name!r}: importing module {module!r} failed: {type(e).__name__}: {msg}") from None
    registry = gymnasium.registry
    if env_id in registry:
        return registry[env_id]
    close = difflib.get_close_matches(env_id, list(registry), n=5, cutoff=0.5)
    where = f" (module {module!r} was imported but did not register it)" if module else ""
    hint = f"closest registered ids: {', '.join(close)}" if close else "no registered id is close"
    raise UnknownTaskError(f"unknown Gymnasium id {env_id!r} in task {name!r}{where}; {hint}")


def _space_error(name: str, what: str, space: Any, why: str) -> ValueError:
    return ValueError(f"task {name!r}: unsupported {what} space {space}; {why}")


def _make(name: str, spec: Any, **kwargs: Any) -> Any:
    """``gymnasium.make`` of ``spec`` without Gymnasium's TimeLimit (our own count caps episodes) or env checker."""
    gymnasium = _gymnasium(name)
    try:
        return gymnasium.make(dataclasses.replace(spec, max_episode_steps=None), disable_env_checker=True, **kwargs)
    except gymnasium.error.DependencyNotInstalled as e:
        raise MissingExtraError(f"task {name!r}: {str(e).strip().splitlines()[0]}") from None


def _spaces(name: str, env: Any) -> dict[str, Any]:
    """What ``GymEnv`` needs of ``env``'s spaces; ValueError (one line, naming the space) for one it cannot use."""
    from gymnasium import spaces

    act = env.action_space
    if not isinstance(act, spaces.Box):
        raise _space_error(name, "action", act, "only a bounded Box action space is supported")
    if not (np.isfinite(act.low).all() and np.isfinite(act.high).all()):
        raise _space_error(name, "action", act, "a Box action space needs finite low and high bounds")
    obs = env.observation_space
    if isinstance(obs, spaces.Box):
        if obs.dtype == np.uint8 and len(obs.shape) == 3:
            raise _space_error(name, "observation", obs, "image observations are not supported (proprio only)")
        flatten, dim = None, int(np.prod(obs.shape))
    else:
        try:
            flatten, dim = obs, int(spaces.utils.flatdim(obs))
        except (NotImplementedError, ValueError, TypeError) as e:
            raise _space_error(name, "observation", obs, f"it cannot be flattened to a vector ({e})") from None
    return {
        "action_shape": tuple(int(n) for n in act.shape),
        "action_low": np.asarray(act.low, dtype=np.float32).reshape(act.shape),
        "action_high": np.asarray(act.high, dtype=np.float32).reshape(act.shape),
        "_action_dtype": act.dtype,
        "_flatten": flatten,
        "obs_shape": (dim,),
    }


_checked: set[str] = set()  # names whose env was built once and whose spaces passed


def check(name: str) -> Any:
    """Everything :class:`GymEnv` would refuse about ``name``, without keeping an env: the id (UnknownTaskError),
    its module, and its spaces (ValueError). Builds the env once per name and process; returns its ``EnvSpec``."""
    spec = resolve(name)
    if name not in _checked:
        env = _make(name, spec)
        try:
            _spaces(name, env)
        finally:
            env.close()
        _checked.add(name)
    return spec


class GymEnv:
    """One Gymnasium env behind ``data.envs.Env``'s API: ``reset() -> obs``, ``step(action) -> (obs, reward, done)``.

    Build it with :func:`data.envs.make_env`. ``gym_env`` is the underlying Gymnasium env (its
    ``unwrapped.model`` / ``unwrapped.data`` are MuJoCo's for the MuJoCo envs); stepping it directly
    bypasses this wrapper's counting, so don't mix the two within an episode.
    """

    obs_kind = "proprio"
    obs_keys: tuple[str, ...] = ()

    def __init__(self, name: str, *, seed: int, action_repeat: int, episode_steps: int, size: int = 64) -> None:
        spec = resolve(name)
        self.task = name
        self.seed = int(seed)
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        self.max_decisions = episode_steps // action_repeat
        self.size = size
        self.camera: int | None = None
        kwargs: dict[str, Any] = {}
        if "rgb_array" in _render_modes(spec):
            kwargs["render_mode"] = "rgb_array"  # MuJoCo envs open no GL context until the first render
        self._env = _make(name, spec, **kwargs)  # our own step count decides the episode's end
        try:
            attrs = _spaces(name, self._env)
        except BaseException:
            self._env.close()
            raise
        self.obs_shape: tuple[int, ...] = attrs.pop("obs_shape")
        self.action_shape: tuple[int, ...] = attrs.pop("action_shape")
        self.action_low: np.ndarray = attrs.pop("action_low")
        self.action_high: np.ndarray = attrs.pop("action_high")
        self._action_dtype = attrs.pop("_action_dtype")
        self._flatten = attrs.pop("_flatten")
        self._seeded = False  # the first reset() without a seed uses the construction seed
        self._steps: int | None = None  # env steps taken this episode; None before reset / after done
        self.terminated = False
        self.truncated = False

    @property
    def gym_env(self) -> Any:
        """The underlying Gymnasium env (``.unwrapped`` is the raw env, e.g. with MuJoCo's ``model``/``data``)."""
        return self._env

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode and return its first observation; ``seed`` reseeds the env's randomness."""
        if seed is None and not self._seeded:
            seed = self.seed
        obs, _ = self._env.reset(seed=None if seed is None else int(seed))
        self._seeded = True
        self._steps = 0
        self.terminated = self.truncated = False
        return self._observe(obs)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Apply ``action`` (clipped to bounds) for ``action_repeat`` env steps; reward is their sum.

        ``done`` is True when the env terminated (``terminated``) or the episode was cut short
        (``truncated``: our step cap, or the env's own truncation).
        """
        if self._steps is None:
            raise RuntimeError(f"{self.task}: call reset() before step() (and after an episode is done)")
        a = checked_action(self, action).astype(self._action_dtype)
        reward = 0.0
        terminated = truncated = False
        for _ in range(self.action_repeat):
            obs, r, terminated, truncated, _ = self._env.step(a)
            reward += float(r)
            self._steps += 1
            if terminated or truncated:
                break
        self.terminated = bool(terminated)
        self.truncated = not self.terminated and (bool(truncated) or self._steps >= self.episode_steps)
        done = self.terminated or self.truncated
        if done:
            self._steps = None
        return self._observe(obs), reward, done

    def render(self, size: int | None = None, camera: int | None = None) -> np.ndarray:
        """The current frame from the env's ``rgb_array`` mode, resized (nearest) to uint8 ``[size, size, 3]``."""
        if camera is not None:
            raise ValueError(f"{self.task}: a camera cannot be chosen for a Gymnasium env, got camera={camera!r}")
        size = self.size if size is None else int(size)
        if getattr(self._env, "render_mode", None) != "rgb_array":
            raise RenderError(f"cannot render {self.task}: the env has no rgb_array render mode")
        try:
            frame = self._env.render()
        except Exception as e:  # the GL backend (or pygame) fails with assorted errors
            msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise RenderError(f"cannot render {self.task}: {type(e).__name__}: {msg}") from None
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] < 3:
            raise RenderError(f"cannot render {self.task}: the env rendered shape {list(frame.shape)}, not [H, W, 3]")
        rows = np.arange(size) * frame.shape[0] // size
        cols = np.arange(size) * frame.shape[1] // size
        return np.ascontiguousarray(frame[rows][:, cols, :3], dtype=np.uint8)

    def control_timestep(self) -> float:
        """Seconds of simulated time per env step (``unwrapped.dt``, else ``1 / metadata["render_fps"]``, else 0.05)."""
        dt = getattr(self._env.unwrapped, "dt", None)
        if dt:
            return float(dt)
        fps = (getattr(self._env, "metadata", None) or {}).get("render_fps")
        return 1.0 / float(fps) if fps else 0.05

    def close(self) -> None:
        self._env.close()

    def _observe(self, obs: Any) -> np.ndarray:
        if self._flatten is not None:
            from gymnasium.spaces.utils import flatten

            obs = flatten(self._flatten, obs)
        return np.asarray(obs, dtype=np.float32).ravel()

    def __repr__(self) -> str:
        return (
            f"GymEnv({self.task!r}, seed={self.seed}, action_repeat={self.action_repeat}, obs_kind={self.obs_kind!r}, "
            f"obs_shape={self.obs_shape}, action_shape={self.action_shape}, max_decisions={self.max_decisions})"
        )


def _render_modes(spec: Any) -> list[str]:
    """The render modes the id's env class declares (none known for a callable entry point without metadata)."""
    from gymnasium.envs.registration import load_env_creator

    creator = spec.entry_point
    try:
        if isinstance(creator, str):
            creator = load_env_creator(creator)
    except Exception:  # gymnasium.make will report a broken entry point itself
        return []
    return list(getattr(creator, "metadata", {}).get("render_modes", []) or [])


def default_episode_steps(name: str) -> int:
    """The id's ``max_episode_steps``, else ``DEFAULT_GYM_EPISODE_STEPS``."""
    steps = resolve(name).max_episode_steps
    return int(steps) if steps else DEFAULT_GYM_EPISODE_STEPS
