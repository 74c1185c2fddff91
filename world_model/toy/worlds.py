"""Analytic toy worlds with known optima: a linear-quadratic regulator and a 2-D point mass.

Each world is both an evaluator factory and a small environment:

* ``world.evaluator(x, horizon)`` scores action sequences from state ``x`` by exact rollouts:
  ``x [n]`` with candidates ``[N, H, A]`` -> returns ``[N]``; ``x [E, n]`` with ``[E, N, H, A]`` ->
  ``[E, N]``, row ``e`` of the candidates rolled out from ``x[e]``.
* ``world.reset(seed) -> x``, ``world.step(u) -> (x, reward, done)`` run one episode of
  ``episode_length`` steps; ``u`` is clipped to ``[action_low, action_high]``.

The dynamics and rewards are pure batched functions of the state passed in (``transition``,
``reward``), so the environment's own state is the only state kept. Everything is computed in
float64 for exactness; ``evaluate`` returns float32 like every other evaluator, while ``cost``,
``optimal_cost`` and friends stay float64 for exact comparisons.
"""

from __future__ import annotations

import torch
from torch import Tensor

from planner.protocols import Rollout, batch_dims

DOUBLE = torch.float64


class ToyWorld:
    """Shared rollout, evaluator and environment machinery; subclasses define the dynamics."""

    name = "toy"
    state_dim: int
    action_dim: int
    action_low: float
    action_high: float
    episode_length: int

    # ----------------------------------------------------------------- to define
    def transition(self, x: Tensor, u: Tensor) -> Tensor:
        """Next state ``[..., n]`` from states ``[..., n]`` and actions ``[..., A]``."""
        raise NotImplementedError

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """Reward ``[...]`` of one step ``x --u--> x_next``."""
        raise NotImplementedError

    def terminal_reward(self, x: Tensor) -> Tensor:
        """Reward ``[...]`` for the state a plan ends in (none by default)."""
        return torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)

    def initial_state(self, generator: torch.Generator) -> Tensor:
        """A start state ``[n]`` drawn from ``generator``."""
        raise NotImplementedError

    # ----------------------------------------------------------------- shared
    def clip(self, u: Tensor) -> Tensor:
        return u.clamp(self.action_low, self.action_high)

    def simulate(self, x: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Roll ``actions [..., H, A]`` out from ``x`` (broadcast to ``[..., n]``), in float64.

        Returns per-step rewards ``[..., H]`` (the last one including ``terminal_reward``) and the
        states visited after each step ``[..., H, n]``. Actions are clipped to the bounds first.
        """
        actions = self.clip(actions.to(DOUBLE))
        x = torch.broadcast_to(x.to(DOUBLE), (*actions.shape[:-2], self.state_dim))
        rewards, states = [], []
        for t in range(actions.shape[-2]):
            u = actions[..., t, :]
            x_next = self.transition(x, u)
            rewards.append(self.reward(x, u, x_next))
            states.append(x_next)
            x = x_next
        rewards[-1] = rewards[-1] + self.terminal_reward(x)
        return torch.stack(rewards, -1), torch.stack(states, -2)

    def evaluator(self, x: Tensor, horizon: int) -> ToyEvaluator:
        """An evaluator of ``horizon``-step action sequences bound to state(s) ``x`` ``[n]`` or ``[E, n]``."""
        return ToyEvaluator(self, x, horizon)

    def reset(self, seed: int = 0) -> Tensor:
        """Start an episode from a state drawn with ``seed``; returns it ``[n]`` (float64)."""
        self.state = self.initial_state(torch.Generator().manual_seed(int(seed))).to(DOUBLE)
        self.t = 0
        return self.state.clone()

    def step(self, u: Tensor) -> tuple[Tensor, float, bool]:
        """Apply ``u [A]`` (clipped to the bounds): the next state, the step's reward, and done."""
        if not hasattr(self, "state"):
            raise RuntimeError(f"{self.name}: call reset() before step()")
        if self.t >= self.episode_length:
            raise RuntimeError(f"{self.name}: the episode is over ({self.episode_length} steps); call reset()")
        u = torch.as_tensor(u, dtype=DOUBLE)
        if tuple(u.shape) != (self.action_dim,):
            raise ValueError(f"{self.name}.step: action must be [{self.action_dim}], got {list(u.shape)}")
        u = self.clip(u)
        x_next = self.transition(self.state, u)
        reward = float(self.reward(self.state, u, x_next))
        self.state, self.t = x_next, self.t + 1
        return x_next.clone(), reward, self.t >= self.episode_length


class ToyEvaluator:
    """Exact rollouts in a ``ToyWorld`` from bound state(s); return = sum of the rewards over the horizon."""

    def __init__(self, world: ToyWorld, x: Tensor, horizon: int) -> None:
        x = torch.as_tensor(x, dtype=DOUBLE)
        if x.ndim not in (1, 2) or x.shape[-1] != world.state_dim:
            raise ValueError(f"{world.name}: state must be [{world.state_dim}] or [E, {world.state_dim}], "
                             f"got {list(x.shape)}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.world, self.x = world, x
        self.shape: tuple[int, ...] = (int(horizon), world.action_dim)

    def _simulate(self, candidates: Tensor) -> tuple[Tensor, Tensor]:
        lead = batch_dims(candidates, self.shape, f"{self.world.name} evaluator")
        if len(lead) == 1 and self.x.ndim != 1:
            raise ValueError(f"{self.world.name} evaluator: bound to {self.x.shape[0]} states [E, n], "
                             f"so candidates must be [E, N, *{list(self.shape)}], got {list(candidates.shape)}")
        if len(lead) == 2 and (self.x.ndim != 2 or lead[0] != self.x.shape[0]):
            raise ValueError(f"{self.world.name} evaluator: candidates {list(candidates.shape)} need states "
                             f"[{lead[0]}, {self.world.state_dim}], bound to {list(self.x.shape)}")
        x = self.x.to(candidates.device)
        # [n] -> [1, n] against [N, ...]; [E, n] -> [E, 1, n] against [E, N, ...]: row e meets x[e].
        return self.world.simulate(x.unsqueeze(-2), candidates)

    def evaluate(self, candidates: Tensor) -> Tensor:
        """Returns ``[N]`` (or ``[E, N]``), float32."""
        rewards, _ = self._simulate(candidates)
        return rewards.sum(-1).to(torch.float32)

    def rollout(self, candidates: Tensor) -> Rollout:
        """Returns, per-step rewards ``[.., H]`` and visited states ``[.., H, n]``, float32."""
        rewards, states = self._simulate(candidates)
        return Rollout(returns=rewards.sum(-1).float(), rewards=rewards.float(), states=states.float())


def _matrix(m: Tensor | list, rows: int, cols: int, what: str) -> Tensor:
    m = torch.as_tensor(m, dtype=DOUBLE)
    if tuple(m.shape) != (rows, cols):
        raise ValueError(f"{what} must be [{rows}, {cols}], got {list(m.shape)}")
    return m


class LinearQuadratic(ToyWorld):
    """``x_{t+1} = A x_t + B u_t`` with cost ``J = Σ_{t<H} (x_tᵀQx_t + u_tᵀRu_t) + x_Hᵀ Q_f x_H``.

    As an evaluator the return of ``u_0..u_{H-1}`` from ``x_0`` is ``−J`` exactly (the terminal
    term is added to the last step's reward). As an environment each step's reward is the stage
    cost's negative ``−(x_tᵀQx_t + u_tᵀRu_t)`` with no terminal term. The defaults are a double
    integrator (position, velocity; dt = 0.2) with ``Q = diag(1, 0.1)``, ``R = 1``, ``Q_f = Q``,
    starts uniform in ``[-1, 1]²`` and bounds ``±3``: the optimal controls from any such start
    for any horizon (``|u| ≤ ‖K‖₁ ≈ 2.2`` for the infinite-horizon gain) lie strictly inside, so
    the bounds never bind and the Riccati solution is the true optimum.

    Args:
        A, B: dynamics ``[n, n]``, ``[n, m]`` (default: the double integrator above).
        Q, R, Qf: stage state, stage action and terminal cost matrices ``[n, n]``, ``[m, m]``, ``[n, n]``.
        action_bound: actions lie in ``[-action_bound, action_bound]``.
        start_bound: episodes start uniform in ``[-start_bound, start_bound]^n``.
        episode_length: steps per episode.
    """

    name = "lqr"

    def __init__(
        self,
        A: Tensor | None = None,
        B: Tensor | None = None,
        Q: Tensor | None = None,
        R: Tensor | None = None,
        Qf: Tensor | None = None,
        action_bound: float = 3.0,
        start_bound: float = 1.0,
        episode_length: int = 50,
    ) -> None:
        dt = 0.2
        A = torch.as_tensor([[1.0, dt], [0.0, 1.0]] if A is None else A, dtype=DOUBLE)
        B = torch.as_tensor([[0.5 * dt * dt], [dt]] if B is None else B, dtype=DOUBLE)
        n = A.shape[0] if A.ndim == 2 else -1
        if A.shape != (n, n) or B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"A must be [n, n] and B [n, m], got {list(A.shape)} and {list(B.shape)}")
        m = B.shape[1]
        self.A, self.B = A, B
        default_q = torch.diag(torch.tensor([1.0, 0.1])) if n == 2 else torch.eye(n)
        self.Q = _matrix(default_q if Q is None else Q, n, n, "Q")
        self.R = _matrix(torch.eye(m) if R is None else R, m, m, "R")
        self.Qf = self.Q.clone() if Qf is None else _matrix(Qf, n, n, "Qf")
        self.state_dim, self.action_dim = n, m
        self.action_low, self.action_high = -float(action_bound), float(action_bound)
        self.start_bound = float(start_bound)
        self.episode_length = int(episode_length)

    def transition(self, x: Tensor, u: Tensor) -> Tensor:
        return x @ self.A.T.to(x) + u @ self.B.T.to(u)

    def stage_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """``xᵀQx + uᵀRu`` for ``[..., n]``, ``[..., m]``."""
        return ((x @ self.Q.to(x)) * x).sum(-1) + ((u @ self.R.to(u)) * u).sum(-1)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        return -self.stage_cost(x, u)

    def terminal_reward(self, x: Tensor) -> Tensor:
        return -((x @ self.Qf.to(x)) * x).sum(-1)

    def initial_state(self, generator: torch.Generator) -> Tensor:
        return (torch.rand(self.state_dim, generator=generator, dtype=DOUBLE) * 2 - 1) * self.start_bound

    def cost(self, x0: Tensor, actions: Tensor) -> Tensor:
        """Exact ``J(x0, u)`` for ``actions [..., H, m]`` from ``x0`` broadcast to ``[..., n]`` (float64)."""
        rewards, _ = self.simulate(torch.as_tensor(x0, dtype=DOUBLE), actions)
        return -rewards.sum(-1)

    # ----------------------------------------------------------------- closed forms
    def riccati(self, horizon: int) -> tuple[Tensor, Tensor]:
        """Finite-horizon Riccati recursion: gains ``K [H, m, n]`` (``u_t = −K_t x_t``) and ``P [H+1, n, n]``.

        ``P_H = Q_f``; ``K_t = (R + BᵀP_{t+1}B)⁻¹ BᵀP_{t+1}A``; ``P_t = Q + AᵀP_{t+1}(A − B K_t)``; the
        optimal cost-to-go from ``x`` at time ``t`` is ``xᵀP_t x``.
        """
        A, B, Q, R = self.A, self.B, self.Q, self.R
        P = [self.Qf]
        K = []
        for _ in range(int(horizon)):
            Pn = P[0]
            Kt = torch.linalg.solve(R + B.T @ Pn @ B, B.T @ Pn @ A)
            P.insert(0, Q + A.T @ Pn @ (A - B @ Kt))
            K.insert(0, Kt)
        return torch.stack(K), torch.stack(P)

    def optimal_actions(self, x0: Tensor, horizon: int) -> Tensor:
        """The optimal open-loop sequence ``[..., H, m]`` from ``x0 [..., n]`` (the bounds never bind)."""
        K, _ = self.riccati(horizon)
        x = torch.as_tensor(x0, dtype=DOUBLE)
        actions = []
        for t in range(int(horizon)):
            u = -x @ K[t].T
            actions.append(u)
            x = self.transition(x, u)
        return torch.stack(actions, -2)

    def optimal_cost(self, x0: Tensor, horizon: int) -> Tensor:
        """``min_u J(x0, u) = x0ᵀP_0 x0`` for ``x0 [..., n]`` -> ``[...]`` (float64)."""
        _, P = self.riccati(horizon)
        x = torch.as_tensor(x0, dtype=DOUBLE)
        return ((x @ P[0]) * x).sum(-1)

    def lqr(self, tol: float = 1e-12, max_iterations: int = 100_000) -> tuple[Tensor, Tensor]:
        """Infinite-horizon gain ``K [m, n]`` (``u = −Kx``) and cost matrix ``P [n, n]``.

        The Riccati recursion iterated to its fixed point (the discrete algebraic Riccati equation).
        """
        A, B, Q, R = self.A, self.B, self.Q, self.R
        P = Q.clone()
        for _ in range(max_iterations):
            K = torch.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
            P_next = Q + A.T @ P @ (A - B @ K)
            if torch.max(torch.abs(P_next - P)) < tol * (1 + torch.max(torch.abs(P))):
                return K, P_next
            P = P_next
        raise RuntimeError("the Riccati iteration did not converge (is (A, B) stabilizable?)")

    def receding_horizon_cost(self, x0: Tensor, horizon: int, steps: int) -> Tensor:
        """Episode cost ``Σ_{t<steps} (x_tᵀQx_t + u_tᵀRu_t)`` of the exact receding-horizon controller.

        At every step it applies the first action of the ``horizon``-step optimum, ``u = −K_0 x``: the
        best any MPC planning over that horizon can do, so MPC's episode cost is compared to this.
        """
        K0 = self.riccati(horizon)[0][0]
        x = torch.as_tensor(x0, dtype=DOUBLE)
        total = torch.zeros(x.shape[:-1], dtype=DOUBLE)
        for _ in range(int(steps)):
            u = -x @ K0.T
            total = total + self.stage_cost(x, u)
            x = self.transition(x, u)
        return total


class PointMass(ToyWorld):
    """A 2-D point mass (double integrator) pushed toward ``goal``; reward ``−‖p_{t+1} − goal‖`` per step.

    State ``[px, py, vx, vy]``, action: acceleration ``[ax, ay]`` in ``[-1, 1]²``, semi-implicit
    Euler with time step ``dt`` (``v ← v + dt·u``, ``p ← p + dt·v``). Episodes start at rest,
    uniform in ``[-start_bound, start_bound]²``, and last ``episode_length`` steps.
    """

    name = "point-mass"

    def __init__(
        self,
        goal: tuple[float, float] = (0.0, 0.0),
        dt: float = 0.1,
        start_bound: float = 1.0,
        episode_length: int = 60,
    ) -> None:
        self.goal = torch.tensor(goal, dtype=DOUBLE)
        if self.goal.shape != (2,):
            raise ValueError(f"goal must be 2 numbers, got {list(goal)}")
        self.dt, self.start_bound, self.episode_length = float(dt), float(start_bound), int(episode_length)
        self.state_dim, self.action_dim = 4, 2
        self.action_low, self.action_high = -1.0, 1.0

    def transition(self, x: Tensor, u: Tensor) -> Tensor:
        v = x[..., 2:] + self.dt * u
        return torch.cat([x[..., :2] + self.dt * v, v], -1)

    def distance(self, x: Tensor) -> Tensor:
        """Distance to the goal ``[...]`` of states ``[..., 4]``."""
        return torch.linalg.vector_norm(x[..., :2] - self.goal.to(x), dim=-1)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        return -self.distance(x_next)

    def initial_state(self, generator: torch.Generator) -> Tensor:
        p = (torch.rand(2, generator=generator, dtype=DOUBLE) * 2 - 1) * self.start_bound
        return torch.cat([p, torch.zeros(2, dtype=DOUBLE)])
