"""MuJoCo itself as the planner's model: a ground-truth :class:`planner.Evaluator`.

Each decision, :meth:`SimulatorEvaluator.capture` snapshots the environment's full physics state
(``mjSTATE_FULLPHYSICS`` plus the solver warm start, so rollouts match ``env.step`` bit for bit);
``evaluate`` then rolls every candidate action sequence out from that state with mujoco's
multithreaded ``rollout`` module, reproducing dm-control's ``Environment.step``: each action is
clipped to the action bounds, set as ``data.ctrl`` (the base ``Task.before_step``) and held for
``action_repeat`` control steps of ``n_sub_steps`` physics steps each. The reward of every control
step comes from the task's own formula, vectorized over the batch where :mod:`world_model.sim.rewards`
has it, else from ``task.get_reward`` state by state on a scratch physics that shares the model.

Timing of one candidate ``[H, A]`` (``r`` = action repeat, ``s`` = n_sub_steps)::

    state0 --a0--> s physics steps → reward 1 … ×r  (decision 0's reward: the r rewards summed)
           --a1--> …                                 (decision 1) … up to decision H-1

Model-side randomization (reacher's target, finger's damping) lives in the ``MjModel``, which is
used directly (never copied), so rollouts always see the environment's current episode. A rollout
that diverges (MuJoCo's bad-state check resets it and the rollout stops, which shows as simulated
time not advancing as it should; or the state goes non-finite) gets NaN rewards from that control
step on, and so a NaN return, which the optimizers treat as the worst; so does a candidate with a
non-finite action.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import mujoco
import mujoco.rollout
import numpy as np
import torch
from torch import Tensor

from planner.protocols import Rollout, batch_dims
from world_model.sim.rewards import BatchReward, StateBatch, batch_reward

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
RewardPath = Literal["vectorized", "python", "auto"]


def state_offset(model: mujoco.MjModel, below: int) -> int:
    """Where a component starts in a FULLPHYSICS state vector: the size of the components before it."""
    return mujoco.mj_stateSize(model, int(_FULL) & below)


def captured_batch_dims(who: str, candidates: Tensor, shape: tuple[int, ...], captured: int,
                        many: bool) -> tuple[int, ...]:  # fmt: skip
    """The leading dims of ``candidates`` (``batch_dims``), checked against the ``captured`` env states: ``[N, *shape]``
    for one captured alone, ``[E, N, *shape]`` with E = ``captured`` when several were (``many``)."""
    lead = batch_dims(candidates, shape, who)
    if len(lead) == 1 and many:
        raise ValueError(
            f"{who}: {captured} environments captured, so candidates must be [E={captured}, N, *{list(shape)}], "
            f"got {list(candidates.shape)}"
        )
    e = lead[0] if len(lead) == 2 else 1
    if e != captured:
        raise ValueError(
            f"{who}: candidates {list(candidates.shape)} are for E={e} environments but "
            f"{captured} state(s) were captured"
        )
    return lead


def candidate_actions(candidates: Tensor, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidates ``[..., H, A]`` as float64 actions ``[EN, H, A]``, non-finite entries 0 and clipped to the bounds
    (what the environment would be sent), and ``[EN]`` whether each row was finite (the others score NaN)."""
    actions = candidates.detach().to("cpu", torch.float64).numpy().reshape(-1, *candidates.shape[-2:])
    finite = np.isfinite(actions).all(axis=(1, 2))
    return np.clip(np.where(np.isfinite(actions), actions, 0.0), low, high), finite


def diverged(at_end: np.ndarray, expected_time: np.ndarray, dt: float, finite: np.ndarray) -> np.ndarray:
    """``[EN, T]``: True from the first control step whose state ``at_end [EN, T, nstate]`` is non-finite or whose time
    is off ``expected_time [EN, T]`` (MuJoCo's bad-state reset restarts the clock), and in every row not ``finite``."""
    bad = ~np.isfinite(at_end).all(axis=2) | (np.abs(at_end[:, :, 0] - expected_time) > dt / 2)
    return np.logical_or.accumulate(bad, axis=1) | ~finite[:, None]


def decision_rollout(lead: tuple[int, ...], decision: np.ndarray, discount: float, states: np.ndarray | None,
                     device: torch.device) -> Rollout:  # fmt: skip
    """Per-decision rewards ``[EN, H]`` (and states ``[EN, H, D]``) as the ``Rollout`` of candidates with leading dims
    ``lead``: the discounted returns beside them, float32 on ``device``."""
    h = decision.shape[1]
    out = {"device": device, "dtype": torch.float32}
    return Rollout(
        returns=torch.as_tensor((decision @ (discount ** np.arange(h))).reshape(lead), **out),
        rewards=torch.as_tensor(decision.reshape(*lead, h), **out),
        states=None if states is None else torch.as_tensor(states.reshape(*lead, h, -1), **out),
    )


class SimulatorEvaluator:
    """Scores action sequences ``[N, H, A]`` (or ``[E, N, H, A]``) by their true return in MuJoCo.

    Args:
        physics: the dm-control physics of the (first) environment; its current state is captured.
        task: that environment's dm-control task (``env.task``): its action bounds and reward.
        horizon: decisions per candidate, ``H``.
        action_repeat: control steps each decision's action is held for.
        n_sub_steps: physics steps per control step (dm-control's control timestep / physics
            timestep); :meth:`from_env` computes it.
        nthread: rollout threads (0: run on the calling thread).
        rewards: ``"vectorized"`` (fail if the task has no batch reward), ``"python"`` (the task's
            ``get_reward`` per state, ~100× slower) or ``"auto"`` (vectorized where available).
        discount: per-decision discount γ of the return Σ_h γ^h r_h (control steps within a
            decision are summed undiscounted).
    """

    def __init__(
        self,
        physics: Any,
        task: Any,
        horizon: int,
        action_repeat: int,
        n_sub_steps: int,
        nthread: int = 2,
        rewards: RewardPath = "auto",
        discount: float = 1.0,
    ) -> None:
        for name, value in (("horizon", horizon), ("action_repeat", action_repeat), ("n_sub_steps", n_sub_steps)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(nthread, int) or nthread < 0:
            raise ValueError(f"nthread must be a non-negative integer, got {nthread!r}")
        if rewards not in ("vectorized", "python", "auto"):
            raise ValueError(f"rewards must be 'vectorized', 'python' or 'auto', got {rewards!r}")
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {discount!r}")
        self.task = task
        self.horizon, self.action_repeat, self.n_sub_steps = horizon, action_repeat, n_sub_steps
        self.discount = float(discount)
        model = physics.model.ptr
        self.nu = model.nu
        self.shape: tuple[int, ...] = (horizon, model.nu)
        spec = task.action_spec(physics)
        self.low = np.broadcast_to(np.asarray(spec.minimum, dtype=np.float64), (model.nu,)).copy()
        self.high = np.broadcast_to(np.asarray(spec.maximum, dtype=np.float64), (model.nu,)).copy()
        vectorized = batch_reward(task, model)
        if rewards == "vectorized" and vectorized is None:
            raise ValueError(
                f"no vectorized reward for task {type(task).__module__}.{type(task).__qualname__}; "
                "use rewards='python' or 'auto'"
            )
        self._reward: BatchReward | None = None if rewards == "python" else vectorized
        self.reward_path = "python" if self._reward is None else "vectorized"
        self.nthread = nthread
        self._pool = mujoco.rollout.Rollout(nthread=nthread)
        self._datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
        self._scratch: dict[int, Any] = {}
        self._sizes = (model.nq, model.nv, model.nu, mujoco.mj_stateSize(model, _FULL))
        self._qpos = state_offset(model, int(mujoco.mjtState.mjSTATE_TIME))
        self._qvel = state_offset(model, int(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS))
        self.capture(physics)

    @classmethod
    def from_env(cls, env: Any, horizon: int, action_repeat: int, **kwargs: Any) -> SimulatorEvaluator:
        """Build from a dm-control ``control.Environment`` (e.g. our wrapper's ``.dm_env``)."""
        n_sub = env.control_timestep() / env.physics.timestep()
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"control timestep is not a multiple of the physics timestep (ratio {n_sub})")
        return cls(env.physics, env.task, horizon, action_repeat, int(round(n_sub)), **kwargs)

    # ------------------------------------------------------------------ state
    def capture(self, physics: Any | Sequence[Any]) -> None:
        """Snapshot the current state of one physics (→ plans ``[N, H, A]``) or of E (→ ``[E, N, H, A]``).

        Call it every decision, after the environment stepped; the physics objects are not modified.
        """
        many = isinstance(physics, (list, tuple))
        physics_list = list(physics) if many else [physics]
        if not physics_list:
            raise ValueError("capture needs at least one physics")
        states, warm = [], []
        for p in physics_list:
            m, d = p.model.ptr, p.data.ptr
            if (m.nq, m.nv, m.nu, mujoco.mj_stateSize(m, _FULL)) != self._sizes:
                raise ValueError("capture: every physics must have the evaluator's model sizes (nq, nv, nu, nstate)")
            state = np.empty(self._sizes[3])
            mujoco.mj_getState(m, d, state, _FULL)
            states.append(state)
            warm.append(d.qacc_warmstart.copy())
        self._physics = physics_list
        self._models = [p.model.ptr for p in physics_list]
        self._states = np.stack(states)  # [E, nstate]
        self._warmstart = np.stack(warm)  # [E, nv]
        self._batched = many

    @property
    def num_envs(self) -> int:
        """E, the number of captured environment states."""
        return len(self._models)

    # ------------------------------------------------------------------ Evaluator
    def evaluate(self, candidates: Tensor) -> Tensor:
        """Returns ``[N]`` (``[E, N]``) float32 of candidates ``[N, H, A]`` (``[E, N, H, A]``); NaN if diverged."""
        return self.rollout(candidates, with_states=False).returns

    def rollout(self, candidates: Tensor, with_states: bool = True) -> Rollout:
        """Returns, per-decision rewards ``[N, H]`` and states ``[N, H, nq + nv]`` (qpos ‖ qvel after each decision)."""
        lead = captured_batch_dims("SimulatorEvaluator", candidates, self.shape, self.num_envs, self._batched)
        if self._pool is None:
            raise RuntimeError("SimulatorEvaluator: used after close()")
        e = lead[0] if len(lead) == 2 else 1
        n = lead[-1]
        h, r, s = self.horizon, self.action_repeat, self.n_sub_steps
        actions, finite = candidate_actions(candidates, self.low, self.high)  # [EN, H, A], [EN]

        extra = int(self._reward is not None and self._reward.needs_sensors)  # sensors of the last state
        control = np.repeat(actions, r * s, axis=1)  # [EN, H·r·s, A]
        if extra:
            control = np.concatenate([control, control[:, -1:]], axis=1)
        models: Any = self._models[0] if e == 1 else [m for m in self._models for _ in range(n)]
        state, sensordata = self._pool.rollout(
            models,
            self._datas,
            np.repeat(self._states, n, axis=0),
            control,
            initial_warmstart=np.repeat(self._warmstart, n, axis=0),
        )
        ends = (np.arange(h * r) + 1) * s - 1  # physics-step index where each control step ends
        at_end = state[:, ends]  # [EN, H·r, nstate]
        ctrl = np.repeat(actions, r, axis=1)  # [EN, H·r, A]: control applied in each control step

        # Divergence: after MuJoCo's bad-state reset, time no longer matches t0 + steps·dt.
        t0 = np.repeat(self._states[:, 0], n)[:, None]
        dt = self._models[0].opt.timestep
        bad = diverged(at_end, t0 + (ends + 1)[None] * dt, dt, finite)

        step_rewards = np.empty((e * n, h * r))
        for k in range(e):
            rows = slice(k * n, (k + 1) * n)
            step_rewards[rows] = self._rewards(
                k, at_end[rows], ctrl[rows], sensordata[rows][:, ends + 1] if extra else None
            )
        step_rewards[bad] = np.nan
        decision = step_rewards.reshape(e * n, h, r).sum(axis=2)  # [EN, H]
        nv = self._models[0].nv
        states = at_end[:, r - 1 :: r, self._qpos : self._qvel + nv] if with_states else None  # after each decision
        return decision_rollout(lead, decision, self.discount, states, candidates.device)

    # ------------------------------------------------------------------ rewards
    def _rewards(self, env: int, states: np.ndarray, ctrl: np.ndarray, sensordata: np.ndarray | None) -> np.ndarray:
        """Rewards ``[N, T]`` of environment ``env``'s states ``[N, T, nstate]`` reached under ``ctrl [N, T, A]``."""
        model = self._models[env]
        n, t = states.shape[:2]
        if self._reward is not None:
            flat = states.reshape(n * t, -1)
            batch = StateBatch(
                model=model,
                qpos=flat[:, self._qpos : self._qpos + model.nq],
                qvel=flat[:, self._qvel : self._qvel + model.nv],
                ctrl=ctrl.reshape(n * t, -1),
                sensordata=None if sensordata is None else sensordata.reshape(n * t, -1),
            )
            with np.errstate(invalid="ignore", over="ignore"):
                return np.asarray(self._reward.fn(self.task, batch), dtype=np.float64).reshape(n, t)
        return self._python_rewards(env, states, ctrl)

    def _python_rewards(self, env: int, states: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """``task.get_reward`` state by state on a scratch copy of the physics that shares its model."""
        physics = self._physics[env]
        scratch = self._scratch.get(id(physics))
        if scratch is None or scratch.model.ptr is not physics.model.ptr:
            scratch = self._scratch[id(physics)] = physics.copy(share_model=True)
        m, d = scratch.model.ptr, scratch.data.ptr
        out = np.full(states.shape[:2], np.nan)
        for idx in np.ndindex(*states.shape[:2]):
            if not np.isfinite(states[idx]).all():
                continue
            mujoco.mj_setState(m, d, states[idx], _FULL)
            d.ctrl[:] = ctrl[idx]
            mujoco.mj_forward(m, d)
            out[idx] = self.task.get_reward(scratch)
        return out

    def close(self) -> None:
        """Stop the rollout thread pool."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> SimulatorEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
