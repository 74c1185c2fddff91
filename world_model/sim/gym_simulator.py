"""The true simulator as the planner's evaluator for Gymnasium envs.

Two evaluators, one factory (:func:`gym_simulator_for`):

* :class:`GymSimulatorEvaluator` — HalfCheetah-v5, Hopper-v5, Walker2d-v5, Ant-v5 and Swimmer-v5.
  :meth:`~GymSimulatorEvaluator.capture` snapshots ``env.unwrapped.data`` (``mjSTATE_FULLPHYSICS`` plus the
  solver warm start ``qacc_warmstart``, and for Ant the main body's ``xpos``, which the env's next reward
  reads as "before"); ``evaluate`` rolls every candidate out from it with mujoco's multithreaded
  ``rollout``, reproducing ``MujocoEnv.do_simulation``: the action, clipped to the action space, is set as
  ``data.ctrl`` and held for ``frame_skip`` ``mj_step`` calls (per env step; ``action_repeat`` env steps per
  decision). Rewards and health terminations come from :mod:`world_model.sim.gym_rewards`, vectorized, from
  the env's own attributes; so the states match ``env.step`` bit for bit and the rewards to float rounding.
  After a candidate's env step terminates (unhealthy with ``terminate_when_unhealthy``), its later rewards
  are 0, as the episode would have ended there (that step's own reward counts, as ``env.step`` returns it).
* :class:`DeepCopySimulatorEvaluator` — any other env with a 1-D ``Box`` action space (Pendulum-v1, a
  user's env): ``capture`` deep-copies ``env.unwrapped`` (:func:`clone_env`: Gymnasium's EzPickle envs, whose
  plain deepcopy would be a *fresh* env, have their ``__dict__`` copied); each candidate steps its own copy of
  that snapshot, its rewards stopping at ``terminated`` (or ``truncated``). Python speed, one step at a time.

Ant's contact cost reads ``cfrc_ext``, which ``mujoco.rollout`` does not return, and its forward reward
reads ``data.body(main_body).xpos``, which after ``mj_step`` with Ant's RK4 integrator holds the kinematics
of RK4's last *stage*, not of the stepped state. Both are computed faithfully: each env step's last physics
step is replayed on a scratch ``MjData`` from the rollout's state before it (``mj_setState``, the same
ctrl, ``mj_step``, ``mj_rnePostConstraint``), which leaves exactly what the env's ``data`` holds then. The
one difference is the solver warm start of that replayed step (zero instead of the previous step's
``qacc``); the constraint solver converges either way and the results agree to ~1e-14 (tests check 1e-5).
The cost is one extra ``mj_step`` per env step and candidate, on the calling thread.

The model is used directly from ``env.unwrapped.model`` at every capture (never copied), so an episode's
model-side randomization is seen. What the evaluator does *not* see: reward or action wrappers around the
env (rewards are the unwrapped env's; an action space that differs from the unwrapped one is refused) and
``TimeLimit`` truncation (planning looks past the episode's end). A diverged rollout (MuJoCo's bad-state
reset shows as simulated time not advancing as it should, or a non-finite state) gets NaN rewards from that
env step on, as does a candidate with a non-finite action; the optimizers treat NaN as the worst.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np
from torch import Tensor

from planner.protocols import Rollout
from world_model.sim.gym_rewards import GYM_REWARDS, StepBatch, class_name, gym_reward
from world_model.sim.simulator import candidate_actions, captured_batch_dims, decision_rollout, diverged, state_offset

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _env_name(env: Any) -> str:
    """The env's registered id where it has one, else its class."""
    spec = getattr(env, "spec", None)
    return getattr(spec, "id", None) or class_name(getattr(env, "unwrapped", env))


def _box_bounds(env: Any, who: str) -> tuple[np.ndarray, np.ndarray]:
    """float64 bounds ``[A]`` of the unwrapped env's 1-D Box action space (other spaces, action wrappers: refused)."""
    inner = env.unwrapped.action_space
    low, high = getattr(inner, "low", None), getattr(inner, "high", None)
    if low is None or high is None or len(getattr(inner, "shape", ()) or ()) != 1:
        raise ValueError(f"{who}: {_env_name(env)} has action space {inner}; only a 1-D Box can be planned")
    outer = env.action_space
    if outer is not inner and (
        getattr(outer, "shape", None) != inner.shape
        or not np.array_equal(getattr(outer, "low", None), low)
        or not np.array_equal(getattr(outer, "high", None), high)
    ):
        raise ValueError(
            f"{who}: {_env_name(env)}'s wrappers change the action space ({outer} outside, {inner} unwrapped); "
            "the simulator steps the unwrapped env, so plan in its action space"
        )
    return np.asarray(low, dtype=np.float64).copy(), np.asarray(high, dtype=np.float64).copy()


def _check_common(horizon: int, action_repeat: int, discount: float) -> None:
    for name, value in (("horizon", horizon), ("action_repeat", action_repeat)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not 0.0 < discount <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount!r}")


def _envs(env: Any | Sequence[Any]) -> tuple[list[Any], bool]:
    """The envs to capture, and whether several were given (→ candidates ``[E, N, H, A]``)."""
    many = isinstance(env, (list, tuple))
    envs = list(env) if many else [env]
    if not envs:
        raise ValueError("capture needs at least one env")
    return envs, many


class GymSimulatorEvaluator:
    """Scores action sequences ``[N, H, A]`` (or ``[E, N, H, A]``) by their true return in a Gymnasium MuJoCo env.

    Args:
        env: a Gymnasium env (wrappers allowed) whose unwrapped class is one of HalfCheetah-v5, Hopper-v5,
            Walker2d-v5, Ant-v5 or Swimmer-v5; its current state is captured.
        horizon: decisions per candidate, ``H``.
        action_repeat: env steps each decision's action is held for.
        nthread: rollout threads (0: run on the calling thread).
        discount: per-decision discount γ of the return Σ_h γ^h r_h (env steps within a decision are summed).
    """

    def __init__(self, env: Any, horizon: int, action_repeat: int = 1, nthread: int = 2, discount: float = 1.0) -> None:
        _check_common(horizon, action_repeat, discount)
        if not isinstance(nthread, int) or nthread < 0:
            raise ValueError(f"nthread must be a non-negative integer, got {nthread!r}")
        unwrapped = env.unwrapped
        reward = gym_reward(unwrapped)
        if reward is None:
            raise ValueError(
                f"GymSimulatorEvaluator: no batch reward for {_env_name(env)} ({class_name(unwrapped)}); known: "
                f"{', '.join(k.rsplit('.', 2)[-2] for k in GYM_REWARDS)}; use gym_simulator_for (deep-copy fallback)"
            )
        self._reward = reward
        self._cls = type(unwrapped)
        self.horizon, self.action_repeat, self.discount = horizon, action_repeat, float(discount)
        self.frame_skip = int(unwrapped.frame_skip)
        self.low, self.high = _box_bounds(env, "GymSimulatorEvaluator")
        model = unwrapped.model
        self.nu = model.nu
        if self.low.shape != (self.nu,):
            raise ValueError(f"GymSimulatorEvaluator: action shape {self.low.shape}, but the model's nu={self.nu}")
        self.shape: tuple[int, ...] = (horizon, self.nu)
        self.nthread = nthread
        self._pool: mujoco.rollout.Rollout | None = mujoco.rollout.Rollout(nthread=nthread)
        self._datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
        self._scratch: dict[int, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        self._sizes = (model.nq, model.nv, model.nu, model.nbody, mujoco.mj_stateSize(model, _FULL))
        self._qpos = state_offset(model, int(mujoco.mjtState.mjSTATE_TIME))
        self._qvel = state_offset(model, int(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS))
        self.capture(env)

    # ------------------------------------------------------------------ state
    def capture(self, env: Any | Sequence[Any]) -> None:
        """Snapshot the current state of one Gymnasium env (→ plans ``[N, H, A]``) or of E (→ ``[E, N, H, A]``).

        Call it every decision, after the env stepped; the envs are not modified. Each env's model and reward
        attributes are read from it as it is now (``env.unwrapped.model``, never a copy).
        """
        envs, many = _envs(env)
        states, warm, xy = [], [], []
        unwrapped = [e.unwrapped for e in envs]
        for u in unwrapped:
            if type(u) is not self._cls:
                raise ValueError(f"capture: expected a {self._cls.__qualname__} env, got {type(u).__qualname__}")
            m, d = u.model, u.data
            if (m.nq, m.nv, m.nu, m.nbody, mujoco.mj_stateSize(m, _FULL)) != self._sizes:
                raise ValueError("capture: every env must have the evaluator's model sizes (nq, nv, nu, nbody, nstate)")
            if int(u.frame_skip) != self.frame_skip:
                raise ValueError(f"capture: env has frame_skip {u.frame_skip}, the evaluator {self.frame_skip}")
            state = np.empty(self._sizes[4])
            mujoco.mj_getState(m, d, state, _FULL)
            states.append(state)
            warm.append(d.qacc_warmstart.copy())
            xy.append(d.body(u._main_body).xpos[:2].copy() if self._reward.needs_last_step else np.zeros(2))
        self._envs = unwrapped
        self._models = [u.model for u in unwrapped]
        self._states = np.stack(states)  # [E, nstate]
        self._warmstart = np.stack(warm)  # [E, nv]
        self._body_xy = np.stack(xy)  # [E, 2]
        self._batched = many

    @property
    def num_envs(self) -> int:
        """E, the number of captured env states."""
        return len(self._envs)

    # ------------------------------------------------------------------ Evaluator
    def evaluate(self, candidates: Tensor) -> Tensor:
        """Returns ``[N]`` (``[E, N]``) float32 of candidates ``[N, H, A]`` (``[E, N, H, A]``); NaN if diverged."""
        return self.rollout(candidates, with_states=False).returns

    def rollout(self, candidates: Tensor, with_states: bool = True) -> Rollout:
        """Returns, per-decision rewards ``[N, H]`` and states ``[N, H, nq + nv]`` (qpos ‖ qvel after each decision)."""
        lead = captured_batch_dims("GymSimulatorEvaluator", candidates, self.shape, self.num_envs, self._batched)
        if self._pool is None:
            raise RuntimeError("GymSimulatorEvaluator: used after close()")
        e, n = self.num_envs, lead[-1]
        h, r, s = self.horizon, self.action_repeat, self.frame_skip
        actions, finite = candidate_actions(candidates, self.low, self.high)  # [EN, H, A], [EN]
        step_actions = np.repeat(actions, r, axis=1)  # [EN, T = H·r, A]: the action of each env step
        models: Any = self._models[0] if e == 1 else [m for m in self._models for _ in range(n)]
        initial = np.repeat(self._states, n, axis=0)  # [EN, nstate]
        state, _ = self._pool.rollout(
            models,
            self._datas,
            initial,
            np.repeat(step_actions, s, axis=1),  # [EN, T·s, A]
            initial_warmstart=np.repeat(self._warmstart, n, axis=0),
        )
        full = np.concatenate([initial[:, None], state], axis=1)  # full[:, j]: the state after j physics steps
        ends = (np.arange(h * r) + 1) * s  # in full: the state after each env step
        at_end = full[:, ends]  # [EN, T, nstate]

        # Divergence: after MuJoCo's bad-state reset, time no longer matches t0 + steps·timestep.
        dt = self._models[0].opt.timestep
        bad = diverged(at_end, initial[:, :1] + ends * dt, dt, finite)

        step_rewards = np.empty((e * n, h * r))
        alive = np.empty((e * n, h * r), dtype=bool)
        for k in range(e):
            rows = slice(k * n, (k + 1) * n)
            step_rewards[rows], alive[rows] = self._rewards(k, full[rows], ends, step_actions[rows], bad[rows])
        step_rewards[bad & alive] = np.nan
        step_rewards[~alive] = 0.0
        decision = step_rewards.reshape(e * n, h, r).sum(axis=2)  # [EN, H]
        nv = self._sizes[1]
        states = at_end[:, r - 1 :: r, self._qpos : self._qvel + nv] if with_states else None  # after each decision
        return decision_rollout(lead, decision, self.discount, states, candidates.device)

    # ------------------------------------------------------------------ rewards
    def _rewards(
        self, k: int, full: np.ndarray, ends: np.ndarray, action: np.ndarray, bad: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rewards ``[N, T]`` of env ``k``'s rollouts ``full [N, 1 + T·s, nstate]``, and whether each step counts.

        A step counts unless an earlier env step of its candidate terminated the episode.
        """
        env, model = self._envs[k], self._models[k]
        nq, nv = self._sizes[:2]
        after, before = full[:, ends], full[:, ends - self.frame_skip]
        qpos = slice(self._qpos, self._qpos + nq)
        extra: dict[str, np.ndarray] = {}
        if self._reward.needs_last_step:
            extra = self._replay_last_steps(k, full[:, ends - 1], action, bad)
        batch = StepBatch(
            qpos=after[..., qpos],
            qvel=after[..., self._qvel : self._qvel + nv],
            qpos_before=before[..., qpos],
            action=action,
            dt=model.opt.timestep * self.frame_skip,
            **extra,
        )
        with np.errstate(invalid="ignore", over="ignore"):
            reward, healthy = self._reward.fn(env, batch)
        reward = np.asarray(reward, dtype=np.float64)
        alive = np.ones(reward.shape, dtype=bool)
        if healthy is not None and env._terminate_when_unhealthy:
            terminated = ~np.asarray(healthy, dtype=bool)
            alive[:, 1:] = ~np.logical_or.accumulate(terminated, axis=1)[:, :-1]
        return reward, alive

    def _replay_last_steps(self, k: int, pre: np.ndarray, action: np.ndarray, bad: np.ndarray) -> dict[str, np.ndarray]:
        """Replay each env step's last ``mj_step`` (+ ``mj_rnePostConstraint``) from ``pre [N, T, nstate]``.

        Returns ``body_xy`` / ``body_xy_before`` ``[N, T, 2]`` (the main body's ``xpos`` as the env's data holds
        it after each step) and ``cfrc_ext [N, T, nbody, 6]``; NaN for diverged steps.
        """
        env, model = self._envs[k], self._models[k]
        cached = self._scratch.get(k)
        if cached is None or cached[0] is not model:
            cached = self._scratch[k] = (model, mujoco.MjData(model))
        data = cached[1]
        body = data.body(env._main_body).id
        n, t = pre.shape[:2]
        xy = np.full((n, t, 2), np.nan)
        cfrc = np.full((n, t, model.nbody, 6), np.nan)
        for i, j in np.ndindex(n, t):
            if bad[i, j]:
                continue
            mujoco.mj_setState(model, data, pre[i, j], _FULL)
            data.qacc_warmstart[:] = 0.0
            data.ctrl[:] = action[i, j]
            mujoco.mj_step(model, data)
            mujoco.mj_rnePostConstraint(model, data)
            xy[i, j] = data.xpos[body, :2]
            cfrc[i, j] = data.cfrc_ext
        before = np.concatenate([np.broadcast_to(self._body_xy[k], (n, 1, 2)), xy[:, :-1]], axis=1)
        return {"body_xy": xy, "body_xy_before": before, "cfrc_ext": cfrc}

    def close(self) -> None:
        """Stop the rollout thread pool."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> GymSimulatorEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def clone_env(env: Any) -> Any:
    """A deep copy of an unwrapped env *with its current state*.

    Gymnasium's ``EzPickle`` envs (all of its MuJoCo envs) pickle as their constructor arguments, so plain
    ``copy.deepcopy`` would build a *fresh* env, silently at its initial state; their ``__dict__`` is deep-copied
    instead. A MuJoCo env's ``mujoco_renderer`` is shared, not copied (once it has rendered it holds a GL
    context, which cannot be copied; the copy never renders). Raises ValueError (one line, naming the env and
    why) when the env cannot be copied.
    """
    memo: dict[int, Any] = {}
    renderer = getattr(env, "__dict__", {}).get("mujoco_renderer")
    if renderer is not None:
        memo[id(renderer)] = renderer
    try:
        if hasattr(env, "_ezpickle_args") and not hasattr(type(env), "__deepcopy__"):
            clone = type(env).__new__(type(env))
            memo[id(env)] = clone
            clone.__dict__.update(copy.deepcopy(env.__dict__, memo))
            return clone
        return copy.deepcopy(env, memo)
    except Exception as err:  # anything the env's state holds that cannot be copied
        why = " ".join(f"{type(err).__name__}: {err}".split())
        raise ValueError(f"cannot plan through {_env_name(env)}: copy.deepcopy of the env failed ({why})") from None


class DeepCopySimulatorEvaluator:
    """Scores action sequences ``[N, H, A]`` (``[E, N, H, A]``) by stepping deep copies of any Gymnasium env.

    Args:
        env: a Gymnasium env (wrappers allowed) with a 1-D Box action space that can be deep-copied (else
            ValueError); its current state is captured.
        horizon: decisions per candidate, ``H``.
        action_repeat: env steps each decision's action is held for.
        discount: per-decision discount γ of the return.
    """

    def __init__(self, env: Any, horizon: int, action_repeat: int = 1, discount: float = 1.0) -> None:
        _check_common(horizon, action_repeat, discount)
        self.horizon, self.action_repeat, self.discount = horizon, action_repeat, float(discount)
        self.low, self.high = _box_bounds(env, "DeepCopySimulatorEvaluator")
        self.shape: tuple[int, ...] = (horizon, self.low.shape[0])
        self._dtype = np.dtype(getattr(env.unwrapped.action_space, "dtype", np.float32) or np.float32)
        self.capture(env)

    def capture(self, env: Any | Sequence[Any]) -> None:
        """Snapshot (deep-copy) the unwrapped env(s) as they are now; the envs are not modified."""
        envs, many = _envs(env)
        self._snapshots = [clone_env(e.unwrapped) for e in envs]
        self._batched = many

    @property
    def num_envs(self) -> int:
        """E, the number of captured env states."""
        return len(self._snapshots)

    def evaluate(self, candidates: Tensor) -> Tensor:
        """Returns ``[N]`` (``[E, N]``) float32 of candidates ``[N, H, A]`` (``[E, N, H, A]``)."""
        return self.rollout(candidates, with_states=False).returns

    def rollout(self, candidates: Tensor, with_states: bool = True) -> Rollout:
        """Returns, per-decision rewards ``[N, H]`` and, where observations are arrays, the observation after each
        decision ``[N, H, obs_dim]`` (the last one repeated once the episode ended)."""
        lead = captured_batch_dims("DeepCopySimulatorEvaluator", candidates, self.shape, self.num_envs, self._batched)
        e, n = self.num_envs, lead[-1]
        h, r = self.horizon, self.action_repeat
        actions, finite = candidate_actions(candidates, self.low, self.high)
        actions = actions.astype(self._dtype)
        rewards = np.zeros((e * n, h))
        observations: list[list[np.ndarray]] = []
        for row in range(e * n):
            obs_row: list[np.ndarray] = []
            observations.append(obs_row)
            if not finite[row]:
                rewards[row] = np.nan
                continue
            sim = clone_env(self._snapshots[row // n])
            ended, obs = False, None
            for step in range(h):
                for _ in range(r):
                    if ended:
                        break
                    obs, reward, terminated, truncated, _ = sim.step(actions[row, step])
                    rewards[row, step] += float(reward)
                    ended = bool(terminated or truncated)
                obs_row.append(np.asarray(obs, dtype=np.float64).ravel())
        sizes = {o.shape for row in observations for o in row}
        states = np.array(observations) if with_states and finite.all() and len(sizes) == 1 else None
        return decision_rollout(lead, rewards, self.discount, states, candidates.device)

    def close(self) -> None:
        """Drop the snapshots."""
        self._snapshots = []

    def __enter__(self) -> DeepCopySimulatorEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def gym_simulator_for(
    env: Any, horizon: int, action_repeat: int = 1, nthread: int = 2, discount: float = 1.0
) -> GymSimulatorEvaluator | DeepCopySimulatorEvaluator:
    """The batched MuJoCo evaluator for the five known v5 envs (by the unwrapped class), the deep-copy one otherwise."""
    if gym_reward(env.unwrapped) is not None:
        return GymSimulatorEvaluator(env, horizon, action_repeat, nthread=nthread, discount=discount)
    return DeepCopySimulatorEvaluator(env, horizon, action_repeat, discount=discount)
