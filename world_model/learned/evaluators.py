"""The RSSM as the planner's evaluator: candidate action sequences scored by imagined rollouts.

``LatentEvaluator(model, belief, horizon)`` holds the current belief (filtered from the real
observations and actions so far) and scores candidates ``[N, H, A]`` (one environment, belief
batch 1) or ``[E, N, H, A]`` (E environments, belief batch E: environment e's candidates are
imagined from belief e only) with one batched prior rollout of E·N·m latent transitions per step.
With m ``particles`` each candidate is imagined m times with sampled stochastic states and its
return is the Monte Carlo mean Û = (1/m) Σ R⁽ⁱ⁾, standard error σ/√m (``rollout().stderr``).

The belief is data: build a new evaluator per decision, or assign ``evaluator.state``.

A model with a continuation head (episodes that end) weighs the reward into imagined state t by the predicted
probability that s_1..s_{t-1} all went on, and the terminal value by that of s_1..s_H (Dreamer's discount
weights): no reward after a predicted end counts, and no value is bootstrapped through one.

By default the rollouts take the fast path (``world_model.learned.fast``: fused weights, row chunks, the
same noise and the same returns up to float rounding); ``fast=False`` uses ``RSSM.imagine`` and
``RSSM.reward`` as written, and models whose layers the fast path does not know fall back to it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from planner.protocols import Rollout, batch_dims
from world_model.learned.fast import (
    DEFAULT_CHUNK,
    UnsupportedModel,
    draw_noise,
    fused_weights,
    imagine_rewards,
    noise_buffer,
)
from world_model.learned.rssm import RSSM, LatentState


class LatentEvaluator:
    """Scores action sequences by the discounted sum of rewards the RSSM imagines for them.

    Args:
        model: a trained RSSM (its device is where rollouts run).
        state: the belief ``[E]`` (deter ``[E, D]``, stoch ``[E, S]``); E = 1 for one environment.
        horizon: H, steps per candidate.
        particles: m, imagined rollouts per candidate (sampled prior states), averaged.
        discount: γ; the return is Σ_t γ^t r̂_{t+1} (+ γ^H V(s_H) with a value head, or γ^H Q(s_H, π(s_H)) with Q
            heads). None: the model's ``planning_discount`` (the Q heads' γ, else 1).
        sample: sample the prior's stochastic state (PlaNet); False follows its mean (needs m = 1).
        seed: seeds the evaluator's own generator for the sampling noise.
        fast: imagine with ``world_model.learned.fast`` (same results up to float rounding); False: ``RSSM.imagine``.
        chunk: rows imagined at a time on the fast path's eager (torch) path (None: all at once).
        kernels: the fast path's C path on the CPU (``world_model.learned.ckernels``): None when it builds here,
            False never (eager torch).
        value: add γ^H times the model's ``terminal_value`` at the last imagined state, when it has one (a value
            head or Q heads); False scores by the imagined rewards alone.
        bf16: imagine with the C path's matmuls in bfloat16 (``imagine_rewards(bf16=True)``; needs the kernels built
            for AVX512_BF16, and the fast path).
    """

    def __init__(
        self,
        model: RSSM,
        state: LatentState,
        horizon: int,
        particles: int = 1,
        discount: float | None = None,
        sample: bool = True,
        seed: int = 0,
        fast: bool = True,
        chunk: int | None = DEFAULT_CHUNK,
        kernels: bool | None = None,
        value: bool = True,
        bf16: bool = False,
    ) -> None:
        if horizon < 1 or particles < 1:
            raise ValueError(f"horizon and particles must be >= 1, got {horizon}, {particles}")
        if not sample and particles > 1:
            raise ValueError(f"particles={particles} needs sample=True (mean rollouts are all the same)")
        discount = model.planning_discount if discount is None else discount
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {discount}")
        self.model = model
        self.state = state
        self.horizon, self.particles, self.discount, self.sample = int(horizon), int(particles), discount, sample
        if bf16 and not fast:
            raise ValueError("bf16 imagination runs on the fast path: it cannot be had with fast=False")
        self.fast, self.chunk, self.kernels, self.bf16 = fast, chunk, kernels, bool(bf16)
        self.value = bool(value) and model.has_terminal_value
        self.shape: tuple[int, ...] = (self.horizon, model.action_dim)
        self.generator = torch.Generator(device=model.device)
        self.generator.manual_seed(int(seed))
        self._weights = discount ** torch.arange(self.horizon, dtype=torch.float32, device=model.device)

    def evaluate(self, candidates: Tensor) -> Tensor:
        """``[N, H, A] -> [N]`` or ``[E, N, H, A] -> [E, N]`` predicted returns."""
        return self._run(candidates, decode=False).returns

    def rollout(self, candidates: Tensor, decode: bool = True) -> Rollout:
        """Returns, mean per-step rewards ``[(E,) N, H]``, stderr (m > 1) and, with ``decode``, the decoded
        imagined observations of the first particle ``[(E,) N, H, ...]`` (uint8 frames for pixel models,
        proprio vectors in raw units otherwise). Decoding costs a decoder pass per step: pass the few
        candidates you want to show."""
        return self._run(candidates, decode=decode)

    @torch.no_grad()
    def _run(self, candidates: Tensor, decode: bool) -> Rollout:
        lead = batch_dims(candidates, self.shape, "LatentEvaluator")
        E = self.state.deter.shape[0]
        if len(lead) == 1 and E != 1:
            raise ValueError(f"LatentEvaluator: candidates [N, H, A] need a belief of batch 1, it has {E}; "
                             f"pass [E={E}, N, H, A]")  # fmt: skip
        if len(lead) == 2 and lead[0] != E:
            raise ValueError(f"LatentEvaluator: candidates {list(candidates.shape)} are for {lead[0]} environments, "
                             f"the belief has {E}")  # fmt: skip
        e, n = (1, lead[0]) if len(lead) == 1 else lead
        m, (H, A) = self.particles, self.shape
        dev = self.model.device
        # Order (env, candidate, particle) for both actions and start states, so they line up.
        actions = candidates.to(dev, torch.float32).reshape(e, n, 1, H, A).expand(e, n, m, H, A).reshape(-1, H, A)
        start = LatentState(*(x.to(dev)[:, None, None].expand(e, n, m, x.shape[-1]).reshape(e * n * m, -1)
                              for x in self.state))  # fmt: skip
        ends = self.model.cont_head is not None
        # with bf16 a plain value head runs inside the kernel's call, at the last state: no states needed for it
        in_kernel = self.value and self.bf16 and self.model.value_head is not None
        states, rewards, values = self._imagine(start, actions, keep_states=decode or ends or
                                                (self.value and not in_kernel), values=in_kernel)  # fmt: skip
        rewards = rewards.reshape(e, n, m, H)
        alive = None
        if ends:  # the reward into s_t counts while s_1..s_{t-1} went on; the value while s_1..s_H all did
            assert states is not None
            goes_on = torch.sigmoid(self.model.continuation_logits(states)).reshape(e, n, m, H)
            alive = torch.cumprod(goes_on, -1)
            before = torch.cat([torch.ones_like(alive[..., :1]), alive[..., :-1]], -1)
            per_particle = (rewards * self._weights * before).sum(-1)
        else:  # γ = 1 weighs every step by exactly 1: the same sums without the product's pass
            per_particle = (rewards if self.discount == 1.0 else rewards * self._weights).sum(-1)  # [e, n, m]
        if self.value:
            if values is None:
                assert states is not None
                values = self.model.terminal_value(LatentState(states.deter[:, -1], states.stoch[:, -1]))
            terminal_value = values.reshape(e, n, m)
            if alive is not None:
                terminal_value = terminal_value * alive[..., -1]
            per_particle = per_particle + self.discount**H * terminal_value
        returns = per_particle[..., 0] if m == 1 else per_particle.mean(-1)  # the mean of one is itself
        stderr = per_particle.std(-1, correction=1) / math.sqrt(m) if m > 1 else None
        shown = None
        if decode:
            first = LatentState(*(x.reshape(e, n, m, H, -1)[:, :, 0] for x in states))
            shown = self.model.to_observation(self.model.decode(first))
        out_dev = candidates.device

        def out(x: Tensor | None) -> Tensor | None:
            if x is None:
                return None
            x = x.to(out_dev)
            return x[0] if len(lead) == 1 else x

        return Rollout(returns=out(returns), rewards=out(rewards.mean(2)), states=out(shown), stderr=out(stderr))

    def _imagine(self, start: LatentState, actions: Tensor, keep_states: bool,
                 values: bool = False) -> tuple[LatentState | None, Tensor, Tensor | None]:  # fmt: skip
        """Imagined states ``[B, H]`` (when kept or on the plain path), rewards ``[B, H]`` and, with ``values`` (the
        bf16 kernel's value head), V at the last states ``[B]``."""
        if self.fast:
            try:
                fused = fused_weights(self.model)
            except UnsupportedModel:
                if self.bf16:
                    raise
                self.fast = False
            else:
                B, H = actions.shape[:2]
                out = noise_buffer(fused, B, H) if self.sample else None
                noise = draw_noise(B, H, self.model.stoch_size, self.sample, self.generator, actions.device, out)
                v = torch.empty(B, dtype=torch.float32, device=actions.device) if values else None
                rewards, states = imagine_rewards(fused, start, actions, noise, self.chunk, keep_states, self.kernels,
                                                  self.bf16, v)  # fmt: skip
                return states, rewards, v
        states = self.model.imagine(start, actions, sample=self.sample, generator=self.generator)
        return states, self.model.reward(states), None
