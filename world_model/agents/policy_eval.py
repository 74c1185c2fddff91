"""Policy evaluators: Monte Carlo estimates Û(θ) of a parametric policy's return, in any model.

Kochenderfer, Wheeler & Wray (ch. 10): Û(θ) = (1/m) Σᵢ R⁽ⁱ⁾ over m rollouts, standard error σ/√m.
Here rollout i starts from start state i (m of them, bound at construction), runs the policy closed
loop for T decisions and earns R⁽ⁱ⁾ = Σ_t γ^t r_t. Candidates are policy parameters ``[N, dim θ]``
(or ``[E, N, dim θ]``, all rolled out from the same starts), so every registered optimizer searches
them through the ordinary ``Evaluator`` protocol: ``evaluate(θ) -> [N]``, ``rollout(θ)`` adds the
per-step mean rewards ``[N, T]`` and the standard error ``[N]`` (None when m = 1).

Three back ends, each a ``PolicyEvaluator``:

* ``ToyPolicyEvaluator`` — a ``world_model.toy.worlds`` world (LQR, point mass), exact rollouts in torch
  float64; the policy observes the state itself; optional Gaussian process noise.
* ``SimulatorPolicyEvaluator`` — MuJoCo itself: all N·m rollouts advance together one decision at
  a time through ``mujoco.rollout`` (open loop within a decision, closed loop across decisions);
  the dm-control observation of every state is computed vectorized for the PlaNet tasks (cartpole,
  reacher, cheetah, ball_in_cup, walker, pendulum; see ``world_model.sim.observations``) or, for other tasks (e.g.
  finger, whose touch sensors need contacts), exactly but slowly by setting each state in a scratch
  physics and calling the task's ``get_observation``. Rewards come from ``world_model.sim.rewards`` (or
  ``get_reward`` on the scratch physics). Between decisions MuJoCo's solver warm start restarts
  from zero (the rolled-out state holds no ``qacc_warmstart``), so tasks with constraints match
  ``env.step`` to solver tolerance rather than bit for bit; constraint-free ones match exactly.
* ``LatentPolicyEvaluator`` — the learned RSSM: from beliefs ``[m]`` (``filter_starts`` filters
  them from dataset episodes at chosen times) the policy acts on the model's decoded observation
  (``decode`` → ``to_observation``), so a policy found in the model runs unchanged in the real
  environment.

Randomness (toy process noise, the RSSM's sampled prior) is common across candidates: every call
redraws the same noise from ``seed`` and gives start i of every candidate the same noise sequence
(PEGASUS-style common random numbers), so Û is a deterministic function of θ, differences between
candidates are not blurred by noise, and a batch equals a loop over its candidates.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np
import torch
from torch import Tensor

from planner.policies import Policy, discount_weights
from planner.protocols import Rollout, batch_dims
from world_model.learned.rssm import RSSM, LatentState
from world_model.sim.observations import batch_observation, flat_observation
from world_model.sim.rewards import BatchReward, StateBatch, batch_reward
from world_model.toy.worlds import ToyWorld

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class PolicyEvaluator:
    """Shared shape handling and Monte Carlo statistics; subclasses implement ``_simulate``.

    Args:
        policy: the parametric policy whose θ are scored.
        horizon: T, decisions per rollout.
        discount: γ of the return Σ_t γ^t r_t.
    """

    def __init__(self, policy: Policy, horizon: int, discount: float = 0.99) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        self.policy = policy
        self.horizon = int(horizon)
        self.discount = float(discount)
        self._weights = discount_weights(self.horizon, self.discount)
        self.shape: tuple[int, ...] = (policy.dim,)

    @property
    def num_starts(self) -> int:
        """m, rollouts (start states) per candidate."""
        raise NotImplementedError

    def _simulate(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """Rewards ``[P, m, T]`` (float64, NaN once diverged) and actions ``[P, m, T, A]`` of θ ``[P, dim]``."""
        raise NotImplementedError

    def _flat(self, candidates: Tensor) -> tuple[tuple[int, ...], Tensor]:
        lead = batch_dims(candidates, self.shape, type(self).__name__)
        return lead, candidates.detach().reshape(-1, self.policy.dim)

    def per_start_returns(self, candidates: Tensor) -> Tensor:
        """``[N, m]`` (or ``[E, N, m]``) discounted return of every rollout, float64."""
        lead, theta = self._flat(candidates)
        rewards, _ = self._simulate(theta)
        return (rewards @ self._weights.to(rewards)).reshape(*lead, self.num_starts)

    def evaluate(self, candidates: Tensor) -> Tensor:
        """Û(θ): ``[N, dim]`` -> ``[N]`` (``[E, N, dim]`` -> ``[E, N]``) mean discounted return, float32."""
        return self.rollout(candidates).returns

    def rollout(self, candidates: Tensor) -> Rollout:
        """Û ``[N]``, mean per-step rewards over the starts ``[N, T]`` and stderr σ/√m ``[N]`` (None for m = 1)."""
        lead, theta = self._flat(candidates)
        rewards, _ = self._simulate(theta)
        per_start = rewards @ self._weights.to(rewards)  # [P, m]
        m = self.num_starts
        stderr = per_start.std(-1, correction=1) / math.sqrt(m) if m > 1 else None
        out = {"dtype": torch.float32, "device": candidates.device}
        return Rollout(
            returns=per_start.mean(-1).reshape(lead).to(**out),
            rewards=rewards.mean(1).reshape(*lead, self.horizon).to(**out),
            stderr=None if stderr is None else stderr.reshape(lead).to(**out),
        )

    def actions(self, candidates: Tensor) -> Tensor:
        """The actions each policy took ``[N, m, T, A]`` (float32): e.g. a policy's plan from the current state."""
        lead, theta = self._flat(candidates)
        _, actions = self._simulate(theta)
        return actions.reshape(*lead, self.num_starts, self.horizon, self.policy.action_dim).to(torch.float32)


# ---------------------------------------------------------------------- toy worlds
class ToyPolicyEvaluator(PolicyEvaluator):
    """Closed-loop rollouts of policies in a ``ToyWorld`` from ``starts [m, n]``; the policy observes the state.

    Args:
        world: the toy world (its ``transition`` and ``reward``; no terminal reward, as its ``step``).
        policy: ``policy.obs_dim`` must be the world's ``state_dim``.
        starts: the m start states ``[m, n]``.
        horizon, discount: as ``PolicyEvaluator``.
        noise_std: std of Gaussian noise added to every transition (0: deterministic).
        seed: seeds the noise, redrawn identically at every call.
    """

    def __init__(self, world: ToyWorld, policy: Policy, starts: Tensor, horizon: int, discount: float = 0.99,
                 noise_std: float = 0.0, seed: int = 0) -> None:  # fmt: skip
        super().__init__(policy, horizon, discount)
        starts = torch.as_tensor(starts, dtype=torch.float64)
        if starts.ndim != 2 or starts.shape[1] != world.state_dim or starts.shape[0] < 1:
            raise ValueError(f"starts must be [m, {world.state_dim}], got {list(starts.shape)}")
        if policy.obs_dim != world.state_dim or policy.action_dim != world.action_dim:
            raise ValueError(f"the policy maps {policy.obs_dim} -> {policy.action_dim}, the world needs "
                             f"{world.state_dim} -> {world.action_dim}")  # fmt: skip
        if not noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.world, self.starts = world, starts
        self.noise_std, self.seed = float(noise_std), int(seed)

    @property
    def num_starts(self) -> int:
        return int(self.starts.shape[0])

    def _simulate(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        p, (m, n), w = theta.shape[0], self.starts.shape, self.world
        noise = None
        if self.noise_std > 0:  # [T, m, n], the same for every policy
            g = torch.Generator().manual_seed(self.seed)
            noise = self.noise_std * torch.randn(self.horizon, m, n, generator=g, dtype=torch.float64)
        x = self.starts.expand(p, m, n)
        theta = theta.to(torch.float64)
        rewards, actions = [], []
        for t in range(self.horizon):
            u = w.clip(self.policy.act(theta, x))
            x_next = w.transition(x, u)
            if noise is not None:
                x_next = x_next + noise[t]
            rewards.append(w.reward(x, u, x_next))
            actions.append(u)
            x = x_next
        return torch.stack(rewards, -1), torch.stack(actions, -2)


# ---------------------------------------------------------------------- the learned model
def filter_starts(model: RSSM, obs: Tensor, actions: Tensor, times: Tensor | Sequence[int]) -> LatentState:
    """Beliefs ``[B]`` filtered (posterior means) from episodes ``obs [B, L, ...]``, ``actions [B, L, A]``.

    Row b's belief is the one after observing rows ``0..times[b]`` of its episode (the data layout of
    ``data.store``: row 0 the reset observation with a zero action).
    """
    times = torch.as_tensor(times, dtype=torch.long)
    B, L = actions.shape[:2]
    assert tuple(times.shape) == (B,) and bool(((times >= 0) & (times < L)).all()), (
        f"times must be [{B}] integers in [0, {L}), got {times.tolist()}"
    )
    with torch.no_grad():
        observed = model.observe(obs.to(model.device), actions.to(model.device, torch.float32), sample=False)
    rows = torch.arange(B)
    return LatentState(observed.states.deter[rows, times], observed.states.stoch[rows, times])


class LatentPolicyEvaluator(PolicyEvaluator):
    """Policies rolled out in the RSSM's imagination from beliefs ``starts [m]``, acting on decoded observations.

    Each step: ô_t = to_observation(decode(s_t)), a_{t+1} = π_θ(ô_t), s_{t+1} ~ p(s | s_t, a_{t+1}),
    r_{t+1} = reward(s_{t+1}). Proprio models only (a pixel policy would need an image encoder).

    Args:
        model: a trained proprio RSSM (its device is where rollouts run).
        policy: ``obs_dim`` and action bounds must fit the model.
        starts: the m beliefs (deter ``[m, D]``, stoch ``[m, S]``).
        horizon, discount: as ``PolicyEvaluator``.
        sample: sample the prior's stochastic state (PlaNet); False follows its mean.
        seed: seeds the sampling noise, redrawn identically at every call.
    """

    def __init__(self, model: RSSM, policy: Policy, starts: LatentState, horizon: int, discount: float = 0.99,
                 sample: bool = True, seed: int = 0) -> None:  # fmt: skip
        super().__init__(policy, horizon, discount)
        if model.obs_kind != "proprio":
            raise ValueError("policy search in a learned model needs a proprio model (policies act on vectors)")
        if policy.obs_dim != model.obs_shape[0] or policy.action_dim != model.action_dim:
            raise ValueError(f"the policy maps {policy.obs_dim} -> {policy.action_dim}, the model has observations "
                             f"[{model.obs_shape[0]}] and actions [{model.action_dim}]")  # fmt: skip
        if starts.deter.ndim != 2 or starts.deter.shape[0] < 1:
            raise ValueError(f"starts must be a LatentState batch [m], got deter {list(starts.deter.shape)}")
        self.model, self.starts, self.sample, self.seed = model, starts, bool(sample), int(seed)

    @property
    def num_starts(self) -> int:
        return int(self.starts.deter.shape[0])

    @torch.no_grad()
    def _simulate(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        model, dev = self.model, self.model.device
        p, m, s = theta.shape[0], self.num_starts, model.stoch_size
        noise = None
        if self.sample:  # [T, m, S], the same for every policy
            g = torch.Generator(device=dev).manual_seed(self.seed)
            noise = torch.randn(self.horizon, m, s, generator=g, device=dev)
        state = LatentState(*(x.to(dev)[None].expand(p, m, x.shape[-1]).reshape(p * m, -1) for x in self.starts))
        theta = theta.to(dev, torch.float32)
        rewards, actions = [], []
        for t in range(self.horizon):
            obs = model.to_observation(model.decode(state)).reshape(p, m, -1)
            a = self.policy.act(theta, obs)  # [P, m, A]
            eps = None if noise is None else noise[t].expand(p, m, s).reshape(p * m, s)
            state = self.model.prior_step(state, a.reshape(p * m, -1), eps)
            rewards.append(model.reward(state).reshape(p, m))
            actions.append(a)
        return torch.stack(rewards, -1).to(torch.float64), torch.stack(actions, -2)


# ---------------------------------------------------------------------- MuJoCo
class SimulatorPolicyEvaluator(PolicyEvaluator):
    """Policies rolled out closed loop in MuJoCo from the states of ``starts`` (m dm-control physics).

    Every decision, the observations of all N·m states are computed, the policies act, and one
    batched ``mujoco.rollout`` call holds each action for ``action_repeat`` control steps of
    ``n_sub_steps`` physics steps (as ``SimulatorEvaluator`` and dm-control's ``env.step`` do). Each
    start keeps its own ``MjModel`` (reacher's target and finger's damping live there), so take the
    starts as ``physics.copy(share_model=False)`` right after each ``reset``. A rollout that diverges
    gets NaN rewards from then on, so a NaN return (the optimizers' worst).

    Args:
        starts: m physics objects in their start states (captured now; they are not modified).
        task: the dm-control task (``env.task``): bounds, observation and reward.
        policy: ``obs_dim`` / action bounds must fit the task.
        horizon, discount: as ``PolicyEvaluator``.
        action_repeat, n_sub_steps: control steps per decision, physics steps per control step.
        nthread: rollout threads (0: the calling thread).
        observations, rewards: ``"vectorized"``, ``"python"`` or ``"auto"`` (vectorized where available).
    """

    def __init__(self, starts: Sequence[Any], task: Any, policy: Policy, horizon: int, action_repeat: int,
                 n_sub_steps: int, discount: float = 0.99, nthread: int = 2, observations: str = "auto",
                 rewards: str = "auto") -> None:  # fmt: skip
        super().__init__(policy, horizon, discount)
        for name, v in (("action_repeat", action_repeat), ("n_sub_steps", n_sub_steps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name, v in (("observations", observations), ("rewards", rewards)):
            if v not in ("vectorized", "python", "auto"):
                raise ValueError(f"{name} must be 'vectorized', 'python' or 'auto', got {v!r}")
        self.task, self.action_repeat, self.n_sub_steps = task, int(action_repeat), int(n_sub_steps)
        self.nthread = int(nthread)
        self._pool: Any = mujoco.rollout.Rollout(nthread=self.nthread)
        self._obs_mode, self._reward_mode = observations, rewards
        self.capture(starts)

    @classmethod
    def from_env(cls, dm_env: Any, starts: Sequence[Any], policy: Policy, horizon: int, action_repeat: int,
                 **kwargs: Any) -> SimulatorPolicyEvaluator:  # fmt: skip
        """Build from a dm-control ``control.Environment`` (its task and control timestep)."""
        n_sub = dm_env.control_timestep() / dm_env.physics.timestep()
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"control timestep is not a multiple of the physics timestep (ratio {n_sub})")
        return cls(starts, dm_env.task, policy, horizon, action_repeat, int(round(n_sub)), **kwargs)

    def capture(self, starts: Sequence[Any]) -> None:
        """Bind the start states: the current state of each physics in ``starts`` (m >= 1)."""
        starts = list(starts)
        if not starts:
            raise ValueError("SimulatorPolicyEvaluator needs at least one start state")
        model0 = starts[0].model.ptr
        sizes = (model0.nq, model0.nv, model0.nu, mujoco.mj_stateSize(model0, _FULL))
        states, warm = [], []
        for p in starts:
            m, d = p.model.ptr, p.data.ptr
            if (m.nq, m.nv, m.nu, mujoco.mj_stateSize(m, _FULL)) != sizes:
                raise ValueError("every start must have the same model sizes (nq, nv, nu, nstate)")
            state = np.empty(sizes[3])
            mujoco.mj_getState(m, d, state, _FULL)
            states.append(state)
            warm.append(d.qacc_warmstart.copy())
        if model0.nu != self.policy.action_dim:
            raise ValueError(f"the policy gives {self.policy.action_dim} actions, the model has {model0.nu}")
        spec = self.task.action_spec(starts[0])
        self.low = np.broadcast_to(np.asarray(spec.minimum, np.float64), (model0.nu,)).copy()
        self.high = np.broadcast_to(np.asarray(spec.maximum, np.float64), (model0.nu,)).copy()
        self._physics = starts
        self._models = [p.model.ptr for p in starts]
        self._states, self._warm = np.stack(states), np.stack(warm)
        self._scratch: list[Any | None] = [None] * len(starts)
        self._datas = [mujoco.MjData(model0) for _ in range(max(1, self.nthread))]
        self._qpos = mujoco.mj_stateSize(model0, int(mujoco.mjtState.mjSTATE_TIME))
        self._qvel = self._qpos + model0.nq
        self._observe_fn = None if self._obs_mode == "python" else batch_observation(self.task, model0)
        if self._obs_mode == "vectorized" and self._observe_fn is None:
            raise ValueError(f"no vectorized observation for task {type(self.task).__qualname__}; use 'auto'")
        self._reward: BatchReward | None = None if self._reward_mode == "python" else batch_reward(self.task, model0)
        if self._reward_mode == "vectorized" and self._reward is None:
            raise ValueError(f"no vectorized reward for task {type(self.task).__qualname__}; use 'auto'")
        obs_dim = len(self._observations(self._states, None)[0])
        if obs_dim != self.policy.obs_dim:
            raise ValueError(f"the task's observations have {obs_dim} entries, the policy expects "
                             f"{self.policy.obs_dim}")

    @property
    def num_starts(self) -> int:
        return len(self._models)

    # ------------------------------------------------------------------ per start: observations, rewards
    def _scratch_physics(self, j: int) -> Any:
        if self._scratch[j] is None:
            self._scratch[j] = self._physics[j].copy(share_model=True)
        return self._scratch[j]

    def _observations(self, states: np.ndarray, starts: np.ndarray | None) -> np.ndarray:
        """Observations ``[B, D]`` of full states ``[B, nstate]``; row b belongs to start ``starts[b]`` (None: b)."""
        starts = np.arange(len(states)) if starts is None else starts
        out: list[np.ndarray | None] = [None] * len(states)
        for j in np.unique(starts):
            rows = np.flatnonzero(starts == j)
            model = self._models[j]
            if self._observe_fn is not None:
                batch = StateBatch(model=model, qpos=states[rows, self._qpos : self._qpos + model.nq],
                                   qvel=states[rows, self._qvel : self._qvel + model.nv], ctrl=np.zeros((len(rows), 0)))
                values = self._observe_fn(batch)
            else:
                physics = self._scratch_physics(j)
                values = []
                for b in rows:
                    if not np.isfinite(states[b]).all():
                        values.append(None)
                        continue
                    mujoco.mj_setState(physics.model.ptr, physics.data.ptr, states[b], _FULL)
                    mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
                    values.append(flat_observation(self.task, physics))
                width = next((len(v) for v in values if v is not None), 0)
                values = np.stack([np.full(width, np.nan) if v is None else v for v in values])
            for k, b in enumerate(rows):
                out[b] = values[k]
        return np.stack(out)  # type: ignore[arg-type]

    def _rewards(self, j: int, states: np.ndarray, ctrl: np.ndarray, sensors: np.ndarray | None) -> np.ndarray:
        """Rewards ``[n, r]`` of start j's rows: states ``[n, r, nstate]`` reached under ``ctrl [n, A]``."""
        model = self._models[j]
        n, r = states.shape[:2]
        if self._reward is not None:
            flat = states.reshape(n * r, -1)
            batch = StateBatch(model=model, qpos=flat[:, self._qpos : self._qpos + model.nq],
                               qvel=flat[:, self._qvel : self._qvel + model.nv], ctrl=np.repeat(ctrl, r, axis=0),
                               sensordata=None if sensors is None else sensors.reshape(n * r, -1))  # fmt: skip
            with np.errstate(invalid="ignore", over="ignore"):
                return np.asarray(self._reward.fn(self.task, batch), np.float64).reshape(n, r)
        physics = self._scratch_physics(j)
        m, d = physics.model.ptr, physics.data.ptr
        out = np.full((n, r), np.nan)
        for idx in np.ndindex(n, r):
            if np.isfinite(states[idx]).all():
                mujoco.mj_setState(m, d, states[idx], _FULL)
                d.ctrl[:] = ctrl[idx[0]]
                mujoco.mj_forward(m, d)
                out[idx] = self.task.get_reward(physics)
        return out

    # ------------------------------------------------------------------ rollouts
    def _simulate(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        if self._pool is None:
            raise RuntimeError("SimulatorPolicyEvaluator: used after close()")
        p, m, a_dim = theta.shape[0], self.num_starts, self.policy.action_dim
        r, s, T = self.action_repeat, self.n_sub_steps, self.horizon
        b = p * m
        start_of = np.tile(np.arange(m), p)  # row b = (policy b // m, start b % m)
        state = np.tile(self._states, (p, 1))
        warm = np.tile(self._warm, (p, 1))
        cold = np.zeros_like(warm)  # the solver warm start after decision 0 (deterministic, see the module doc)
        models: Any = self._models[0] if m == 1 else [self._models[j] for j in start_of]
        theta = theta.to("cpu", torch.float32)
        extra = int(self._reward is not None and self._reward.needs_sensors)
        ends = (np.arange(r) + 1) * s - 1  # physics-step index where each control step ends
        dt = self._models[0].opt.timestep
        rewards = np.empty((b, T))
        actions = np.empty((b, T, a_dim), dtype=np.float32)
        bad = np.zeros(b, dtype=bool)
        for t in range(T):
            obs = self._observations(state, start_of)
            bad |= ~np.isfinite(obs).all(1)
            # The real env hands the policy float32 observations; so does this.
            o = torch.as_tensor(np.where(np.isfinite(obs), obs, 0.0).astype(np.float32)).reshape(p, m, -1)
            act = self.policy.act(theta, o).reshape(b, a_dim).numpy()
            actions[:, t] = act
            ctrl = np.clip(act.astype(np.float64), self.low, self.high)
            control = np.repeat(ctrl[:, None], r * s + extra, axis=1)
            states, sensordata = self._pool.rollout(models, self._datas, state, control,
                                                    initial_warmstart=warm if t == 0 else cold)  # fmt: skip
            at_end = states[:, ends]  # [B, r, nstate]
            t0 = state[:, 0:1]
            expected = t0 + (ends + 1)[None] * dt
            bad |= ~np.isfinite(at_end).all(axis=(1, 2)) | (np.abs(at_end[:, :, 0] - expected) > dt / 2).any(1)
            step = np.empty((b, r))
            for j in range(m):
                rows = np.flatnonzero(start_of == j)
                sensors = sensordata[rows][:, ends + 1] if extra else None
                step[rows] = self._rewards(j, at_end[rows], ctrl[rows], sensors)
            rewards[:, t] = np.where(bad, np.nan, step.sum(1))
            state = np.where(bad[:, None], self._states[start_of], states[:, r * s - 1])  # keep bad rows finite
        return (torch.as_tensor(rewards).reshape(p, m, T), torch.as_tensor(actions).reshape(p, m, T, a_dim))

    def close(self) -> None:
        """Stop the rollout thread pool."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> SimulatorPolicyEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- controllers
class PolicyController:
    """A saved policy as a fixed controller: ``controller(obs) -> action`` (numpy), no planning.

    It has ``reset()`` and ``last_plan`` like an MPC agent, so run-mpc's loop drives it unchanged;
    ``last_plan`` is a one-step ``planner.Plan`` with the decision's wall time.
    """

    #: No model to roll plans out in (the agents' ``evaluator``, which run-mpc's recording reads).
    evaluator = None

    def __init__(self, policy: Policy, theta: Tensor) -> None:
        self.policy, self.theta = policy, torch.as_tensor(theta, dtype=torch.float32).reshape(1, -1)
        assert self.theta.shape[1] == policy.dim, f"theta must be [{policy.dim}], got {list(self.theta.shape)}"
        self.last_plan: Any = None

    def reset(self) -> None:
        self.last_plan = None

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, callback: Any = None) -> np.ndarray:
        import time

        from planner.mpc import Plan

        start = time.perf_counter()
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, 1, -1)
        action = self.policy.act(self.theta, o)[0, 0]
        self.last_plan = Plan(solution=action[None].clone(), action=action.clone(),
                              best_return=torch.tensor(float("nan")), evaluations=0, iterations=0,
                              time_ms=(time.perf_counter() - start) * 1000)  # fmt: skip
        return action.numpy().astype(np.float32)

    def close(self) -> None:
        """Nothing to release (for symmetry with the simulator agent)."""


def check_policy_fits(policy: Policy, obs_dim: int, low: Any, high: Any) -> None:
    """ValueError saying what differs when ``policy`` does not fit observations ``[obs_dim]`` and the action box."""
    low_t = torch.as_tensor(np.asarray(low, dtype=np.float64)).reshape(-1)
    high_t = torch.as_tensor(np.asarray(high, dtype=np.float64)).reshape(-1)
    if policy.obs_dim != obs_dim:
        raise ValueError(f"the policy observes [{policy.obs_dim}] vectors, the task gives [{obs_dim}]")
    if policy.action_dim != low_t.numel() or not (
        torch.allclose(policy.low, low_t, atol=1e-6) and torch.allclose(policy.high, high_t, atol=1e-6)
    ):
        raise ValueError(f"the policy's action box {policy.low.tolist()}..{policy.high.tolist()} is not the task's "
                         f"{low_t.tolist()}..{high_t.tolist()}")  # fmt: skip


def attach_policy_prior(mpc: Any, prior_source: Callable[[], Tensor | None]) -> None:
    """Make ``mpc`` (one environment) put ``prior_source()`` — ``[H, A]``, e.g. a policy's rollout from the
    current state — among its first candidates each decision and start its distribution there."""
    if len(mpc.optimizers) != 1:
        raise ValueError(f"a policy prior needs one environment, the MPC plans {len(mpc.optimizers)}")
    mpc.prior = prior_source
    mpc.reset()


def simulator_prior(dm_env: Any, policy: Policy, theta: Tensor, horizon: int, action_repeat: int
                    ) -> Callable[[], Tensor]:  # fmt: skip
    """``prior_source`` for a simulator agent: the policy's closed-loop actions ``[H, A]`` from ``dm_env``'s
    current physics state, rolled out in MuJoCo."""
    evaluator = SimulatorPolicyEvaluator.from_env(dm_env, [dm_env.physics], policy, horizon, action_repeat,
                                                  discount=1.0, nthread=0)  # fmt: skip
    theta = torch.as_tensor(theta, dtype=torch.float32).reshape(1, -1)

    def source() -> Tensor:
        evaluator.capture([dm_env.physics])
        return evaluator.actions(theta)[0, 0]

    return source


def latent_prior(model: RSSM, agent: Any, policy: Policy, theta: Tensor, horizon: int, seed: int = 0
                 ) -> Callable[[], Tensor | None]:  # fmt: skip
    """``prior_source`` for a latent agent: the policy's actions ``[H, A]`` imagined from ``agent.belief``
    (the belief the agent has just filtered, read when the decision's search starts)."""
    theta = torch.as_tensor(theta, dtype=torch.float32).reshape(1, -1)

    def source() -> Tensor | None:
        belief = getattr(agent, "belief", None)
        if belief is None:
            return None
        evaluator = LatentPolicyEvaluator(model, policy, belief, horizon, discount=1.0, sample=False, seed=seed)
        return evaluator.actions(theta)[0, 0]

    return source


def apply_policy_flags(agent: Any, mpc: Any, env: Any, model: RSSM | None, *, policy_file: Any = None,
                       prior_file: Any = None, seed: int = 0) -> tuple[Any, Any]:  # fmt: skip
    """run-mpc's ``--policy`` / ``--policy-prior``: the (agent, controller) pair to run.

    ``policy_file``: a ``PolicyController`` replaces both (the planning agent is closed). ``prior_file``:
    the MPC keeps planning, but each decision its first candidates include the policy's rollout from
    the current state (MuJoCo when ``model`` is None, else imagined from the agent's belief) and its
    distribution starts there. ``env`` is the real environment (``obs_shape``, bounds, ``dm_env``).
    Raises ValueError (``PolicyError``) for a bad file or a policy that does not fit the task.
    """
    from world_model.policy_files import load_policy

    if policy_file is not None and prior_file is not None:
        raise ValueError("give --policy or --policy-prior, not both")
    policy, theta = load_policy(policy_file if policy_file is not None else prior_file)
    check_policy_fits(policy, int(np.prod(env.obs_shape)), env.action_low, env.action_high)
    if policy_file is not None:
        agent.close()
        controller = PolicyController(policy, theta)
        return controller, controller
    horizon = mpc.shape[0]
    if model is None:
        source = simulator_prior(env.dm_env, policy, theta, horizon, env.action_repeat)
    else:
        source = latent_prior(model, agent, policy, theta, horizon, seed=seed)
    attach_policy_prior(mpc, source)
    return agent, mpc


__all__ = [
    "LatentPolicyEvaluator",
    "PolicyController",
    "PolicyEvaluator",
    "SimulatorPolicyEvaluator",
    "ToyPolicyEvaluator",
    "apply_policy_flags",
    "attach_policy_prior",
    "check_policy_fits",
    "filter_starts",
    "latent_prior",
    "simulator_prior",
]
