"""Planning agents: an MPC controller bound, decision by decision, to a model of the world.

An agent is a policy ``agent(obs) -> action`` (numpy in, numpy out) that can be reset between
episodes; internally it keeps what its evaluator needs (the latent belief, or nothing but the
real physics) and plans with ``planner.MPC`` every call. The environment is duck-typed — only
``physics`` (for the simulator agent) is used — so this module never imports ``data``.

* ``LatentAgent``: filters the belief with each real observation and the action that led to it,
  then plans through the RSSM (``LatentEvaluator``).
* ``SimulatorAgent``: captures the environment's true physics state and plans through MuJoCo
  itself (``SimulatorEvaluator``; a Gymnasium task's through ``gym_simulator_for``) — PlaNet's "CEM + true
  simulator" row.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from planner.mpc import MPC
from planner.search import Callback
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.rssm import RSSM, LatentState
from world_model.sim.gym_simulator import gym_simulator_for
from world_model.sim.simulator import SimulatorEvaluator


class LatentAgent:
    """Plans through a trained RSSM from the belief filtered out of the real observations.

    Args:
        model: the trained RSSM (in eval mode; its device is where planning runs).
        mpc: the controller, one environment, optimizers of shape ``(H, A)``.
        particles: imagined rollouts per candidate (m), averaged into the return.
        seed: seeds the imagination noise.
        value: with a value head, add V(s_H) to each imagined return (False: the imagined rewards alone).
        actor: with an actor head, its plans are candidates (the search still starts from the warm start): in a
            model with Q heads, ``policy_samples`` of them in every iteration (TD-MPC2's); otherwise its mean plan
            in each decision's first iteration.
        policy_samples: P, the actor's plans among the candidates of a Q model: its mean plan (its mean actions
            along the prior's mean path from the belief) and P − 1 with its sampled actions. None: 24 of every
            512 candidates, TD-MPC2's share (at least 1).
        bf16: imagine with the matmuls in bfloat16 (``LatentEvaluator``'s ``bf16``; AVX512_BF16 kernels).
    """

    def __init__(self, model: RSSM, mpc: MPC, particles: int = 1, seed: int = 0, value: bool = True,
                 actor: bool = True, policy_samples: int | None = None, bf16: bool = False) -> None:  # fmt: skip
        self.model, self.mpc, self.particles, self.seed, self.value = model, mpc, particles, seed, value
        self.bf16 = bool(bf16)
        self.actor = bool(actor) and model.actor_head is not None
        every = model.q_ensemble is not None
        if policy_samples is None:
            population = int(mpc.optimizers[0].options.get("population", 1))
            policy_samples = max(1, round(population * 24 / 512)) if every else 1
        if policy_samples < 1:
            raise ValueError(f"policy_samples must be >= 1, got {policy_samples}")
        self.policy_samples = int(policy_samples)
        if self.actor:
            if mpc.prior is not None:
                raise ValueError("the MPC has a prior already; an actor-head model plans with its own (actor=False)")
            mpc.prior, mpc.prior_start, mpc.prior_every = self.actor_plan, False, every
        self.reset()

    @torch.no_grad()
    def actor_plan(self) -> torch.Tensor | None:
        """``[H, A]``: the actor's mean action at each state of the prior's mean path from the belief; with
        ``policy_samples`` P > 1, ``[P, H, A]``: that plan first, then P − 1 of its sampled actions."""
        if self.belief is None:
            return None
        P, H = self.policy_samples, self.mpc.shape[0]
        state = LatentState(*(x.expand(P, -1) for x in self.belief))
        noise = torch.randn((H, P, self.model.action_dim), generator=self._generator, device=self.model.device)
        noise[:, 0] = 0.0
        actions = []
        for t in range(H):
            action = self.model.policy(state, None if P == 1 else noise[t])
            actions.append(action)
            state = self.model.prior_step(state, action)
        plans = torch.stack(actions, 1)  # [P, H, A]
        return plans[0] if P == 1 else plans

    def reset(self) -> None:
        """Start an episode: the belief is rebuilt from the next (reset) observation."""
        self.mpc.reset()
        self.belief: LatentState | None = None
        self._last_action = torch.zeros(1, self.model.action_dim, device=self.model.device)
        self.evaluator: LatentEvaluator | None = None
        self._decision = 0
        self._generator = torch.Generator(device=self.model.device).manual_seed(self.seed * 1_000_003 + 7)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, callback: Callback | None = None) -> np.ndarray:
        """Filter ``obs`` into the belief (with the action that led to it), plan, return the action ``[A]``."""
        device = self.model.device
        o = torch.as_tensor(np.asarray(obs), device=device).unsqueeze(0)
        prev = self.model.initial_state(1, device) if self.belief is None else self.belief
        self.belief = self.model.filter_step(prev, self._last_action, o)
        self.evaluator = LatentEvaluator(
            self.model, self.belief, self.mpc.shape[0], particles=self.particles,
            seed=self.seed * 1_000_003 + self._decision, value=self.value, bf16=self.bf16,
        )
        action = self.mpc.act(self.evaluator, callback=callback)
        self._last_action = action.to(device).reshape(1, -1)
        self._decision += 1
        return action.detach().cpu().numpy().astype(np.float32)

    def close(self) -> None:
        """Nothing to release (the simulator agent has rollout threads to stop)."""


class SimulatorAgent:
    """Plans through MuJoCo itself from the environment's true current state.

    Args:
        env: anything with ``physics`` (the live dm-control physics) and ``dm_env`` (its
            ``control.Environment``), e.g. ``data.envs.Env``; or with ``gym_env`` (a Gymnasium env,
            ``data.gym_envs.GymEnv``).
        mpc: the controller, one environment, optimizers of shape ``(H, A)``.
        action_repeat: control steps each decision's action is held for.
        nthread: rollout threads.
    """

    def __init__(self, env: Any, mpc: MPC, action_repeat: int, nthread: int = 2) -> None:
        self.env, self.mpc = env, mpc
        self.gym_env = getattr(env, "gym_env", None)  # a Gymnasium task (data.gym_envs.GymEnv)
        self.evaluator: Any
        if self.gym_env is not None:
            self.evaluator = gym_simulator_for(self.gym_env, mpc.shape[0], action_repeat, nthread=nthread)
        else:
            self.evaluator = SimulatorEvaluator.from_env(env.dm_env, mpc.shape[0], action_repeat, nthread=nthread)
        self.reset()

    def reset(self) -> None:
        self.mpc.reset()

    def __call__(self, obs: np.ndarray, callback: Callback | None = None) -> np.ndarray:
        """Capture the true state, plan, return the action ``[A]`` (``obs`` is not needed)."""
        self.evaluator.capture(self.env.physics if self.gym_env is None else self.gym_env)
        return self.mpc.act(self.evaluator, callback=callback).cpu().numpy().astype(np.float32)

    def close(self) -> None:
        self.evaluator.close()

