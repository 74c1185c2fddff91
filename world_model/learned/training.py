"""Training the RSSM: the ELBO, one optimizer step, validation metrics and the training loop.

The loop takes an iterator of batches (``{"obs" or "pixels": [B, L, ...], "action": [B, L, A],
"reward": [B, L]}`` as numpy arrays or tensors) so it knows nothing about where data lives; the
train-model script hands it the sequence sampler wrapped in ``BlockSeededBatches``, which makes the
batch drawn at step i a function of (seed, i) alone — what lets ``--resume`` reproduce an
uninterrupted run exactly.

Named settings (``planet``, ``cpu``, ``tiny``) are in ``world_model.presets``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from world_model.learned.adam import Adam, FusedAdam
from world_model.learned.critic import polyak, random_pair_min, two_hot_loss, two_hot_value
from world_model.learned.rssm import RSSM, Gaussian, LatentState, kl_divergence

NONFINITE_POLICIES = ("stop", "skip")
FREE_NATS_MODES = ("step", "mean")
ACTOR_VALUES = ("imagined", "data")


@dataclass(frozen=True)
class TrainConfig:
    """How the RSSM is trained (PlaNet's optimizer and loss settings by default)."""

    batch: int = 16
    """Sequences per batch (B)."""
    length: int = 32
    """Steps per sequence (L)."""
    lr: float = 1e-3
    """Adam learning rate."""
    eps: float = 1e-4
    """Adam epsilon."""
    grad_clip: float = 1000.0
    """Global gradient-norm clip."""
    free_nats: float = 3.0
    """KL below this many nats is not penalized (how it is compared: ``free_nats_mode``)."""
    free_nats_mode: str = "step"
    """Where the free nats clamp: ``step`` — each sequence element's KL, mean(max(KL[b, t], f)), PlaNet's
    ``compute_losses``; ``mean`` — the batch's mean KL, max(mean KL, f), Dreamer v1/v2's form. Per step, the
    elements above f keep their gradient when the mean is below it; with the mean form nothing moves then."""
    kl_scale: float = 1.0
    """Weight of the (clamped) KL term."""
    kl_balance: float = 0.5
    """Share α of the KL gradient that trains the prior, 1 − α pulls the posterior (DreamerV2's KL
    balancing); 0.5 is PlaNet's plain KL. The loss's value is the same clamped KL for every α."""
    reward_scale: float = 10.0
    """Weight of the reward term (PlaNet's official code uses 10)."""
    value_discount: float = 0.99
    """γ of the value head's return (per decision; only models with ``RSSMConfig.value`` use the value fields)."""
    value_lambda: float = 0.95
    """λ of its TD(λ) targets: 1 is the sequence's discounted reward sum bootstrapped at its end, 0 one-step TD."""
    value_scale: float = 1.0
    """Weight of the value term."""
    value_expectile: float = 0.5
    """τ of the value's regression to its targets: the loss weighs errors |τ − 1(target < V)| · (target − V)², so
    0.5 is the plain squared error (the mean return of the data's policy) and τ > 0.5 an upper expectile (IQL,
    Kostrikov et al. 2021): the return of the better behaviour the data holds, nearer the planner's own than the
    noisy policy's that collected it. Applies to the data's value (no actor head, or ``actor_value = "data"``)."""
    actor_horizon: int = 15
    """Decisions the actor imagines from each filtered state (models with ``RSSMConfig.actor``; Dreamer's 15)."""
    actor_lr: float = 8e-5
    """Adam learning rate of the actor head (Dreamer v1's; the value head keeps ``lr``)."""
    actor_entropy: float = 1e-4
    """Weight of the actor's entropy bonus (of its Gaussian before the tanh)."""
    actor_value: str = "imagined"
    """What the value head learns in a model with an actor head: ``imagined`` — the actor's return along its own
    imagined rollouts (Dreamer's); ``data`` — the data's return, as without an actor (``value_loss``, its
    expectile included), which the actor's imagined λ-returns are then bootstrapped with (TD-MPC2's policy
    maximizes the value learned from the planner's data)."""
    actor_starts: int = 128
    """Filtered states of each batch the actor imagines from, evenly spaced over its B·L (0: all of them). Its
    imagination costs ~7x a world-model update from all 512 of the ``cpu`` preset's."""
    q_rollout: int = 3
    """Models with Q heads (``RSSMConfig.q_heads``): prior steps rolled out from each filtered start under the data's
    actions; the Q heads and the actor learn on all of them (TD-MPC2's horizon of 3)."""
    q_rho: float = 0.5
    """Weight ρ^j of the j-th rolled-out state in the Q and actor losses (TD-MPC2's 0.5)."""
    q_tau: float = 0.01
    """Polyak rate of the Q target (TD-MPC2's 0.01 per update). The return propagates about τ per update, so at the
    ``cpu`` preset's 100 updates per episode (~10k per 100k env steps, TD-MPC2 does 5-10× more) 0.01 leaves Q far
    short of the return (``benchmarks/q_propagation.py``)."""
    q_starts: int = 128
    """Filtered states of each batch the Q rollouts start from, evenly spaced (0: every state with q_rollout steps
    after it)."""
    value_rollout: int = 0
    """The value head (of a model without an actor) also learns on prior states: from each filtered state, this many
    sampled prior steps under the data's actions, V there regressed to the λ-return of the filtered state the data
    reached (the planner asks V about prior states H steps out; 0: filtered states only)."""
    value_updates: int = 1
    """Value updates per model update: those after the first update the value heads alone (the Q heads and their
    actor, the V ensemble, or the value head of a model without an actor) on the batch's filtered states, each with
    its target's Polyak step, at a fraction of a model update's cost."""
    openloop_horizon: int = 12
    """Steps rewards are predicted open loop in validation (PlaNet's planning horizon)."""
    value_tau: float = 0.01
    """Polyak rate of the V ensemble's target per update (``RSSMConfig.value_heads``; TD-MPC2's 0.01 for its Q). The
    TD(λ) targets carry the data's rewards over the sequence, so the target network sets only their bootstrap."""
    compile: bool = False
    """Run the update's observe loop through ``torch.compile`` (``world_model.learned.compiled``): the same random
    numbers, another rounding, so off by default; a run keeps it."""
    fused: bool = False
    """Run the update's observe loop with a hand-written backward (``world_model.learned.fused``) and Adam with its
    fused kernel: the same random numbers, another rounding (the weight gradients' sums run over the whole sequence at
    once), so off by default; a run keeps it. Not with ``compile``."""
    bf16: bool = False
    """With ``fused``: the world model's batched matmuls (encoder, prior, decoder, reward head, the observe loop's
    inputs and weight gradients) in bfloat16 with float32 accumulation (``torch.autocast``); the recurrence, the
    losses, the value heads and Adam stay float32. Another rounding, so off by default; a run keeps it."""
    on_nonfinite: str = "stop"
    """A non-finite loss or gradient: ``stop`` (raise, keep the last checkpoint) or ``skip`` the batch."""


class NonFiniteLossError(RuntimeError):
    """A training step produced a non-finite loss or gradient; no update was applied."""

    def __init__(self, step: int, values: Mapping[str, float]) -> None:
        parts = ", ".join(f"{k}={v:.4g}" for k, v in values.items())
        super().__init__(f"non-finite loss at step {step} ({parts})")
        self.step = step
        self.values = dict(values)


def obs_key(model: RSSM) -> str:
    """The batch key holding this model's observations."""
    return "pixels" if model.obs_kind == "pixels" else "obs"


def batch_tensors(model: RSSM, batch: Mapping[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
    """``(obs [B, L, ...], action [B, L, A], reward [B, L])`` on the model's device."""
    key = obs_key(model)
    if key not in batch:
        raise KeyError(f"batch has no {key!r} for a {model.obs_kind} model (keys: {sorted(batch)})")
    dev = model.device
    obs = batch[key]
    obs = obs.to(dev) if isinstance(obs, Tensor) else torch.from_numpy(np.asarray(obs)).to(dev)
    action = torch.as_tensor(batch["action"], dtype=torch.float32, device=dev)
    reward = torch.as_tensor(batch["reward"], dtype=torch.float32, device=dev)
    B, L = action.shape[:2]
    assert tuple(reward.shape) == (B, L), f"reward must be [B, L] = [{B}, {L}], got {list(reward.shape)}"
    return obs, action, reward


class Ends(NamedTuple):
    """Where a batch's episodes end (models with a continuation head): ``mask [B, L]`` 1 on real rows, 0 on the
    sampler's padding after a short episode; ``terminal [B, L]`` 1 on the row whose observation ended its episode."""

    mask: Tensor
    terminal: Tensor


def batch_ends(model: RSSM, batch: Mapping[str, Any]) -> Ends | None:
    """The batch's ``Ends`` for a model with a continuation head (all real and none terminal where the batch has no
    ``mask`` / ``terminal``); None for the others, which train as they always have."""
    if model.cont_head is None:
        return None
    dev = model.device
    B, L = np.shape(batch["reward"])[:2]
    mask = batch.get("mask")
    terminal = batch.get("terminal")
    mask = torch.ones(B, L, device=dev) if mask is None else torch.as_tensor(mask, dtype=torch.float32, device=dev)
    terminal = (torch.zeros(B, L, device=dev) if terminal is None
                else torch.as_tensor(terminal, dtype=torch.float32, device=dev))  # fmt: skip
    for name, x in (("mask", mask), ("terminal", terminal)):
        assert tuple(x.shape) == (B, L), f"{name} must be [B, L] = [{B}, {L}], got {list(x.shape)}"
    return Ends(mask, terminal)


def _mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """The mean of ``x`` over its real rows: all of them without a mask, else Σ mask·x / Σ mask."""
    if mask is None:
        return x.mean()
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def elbo(
    model: RSSM,
    obs: Tensor,
    action: Tensor,
    reward: Tensor,
    config: TrainConfig,
    generator: torch.Generator | None = None,
    sample: bool = True,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Negative ELBO (to minimize) of sequences ``[B, L, ...]`` and its parts (each averaged over B, L); with a
    value head, the loss to minimize adds ``value_scale`` × ``value_loss``, while ``parts["loss"]`` stays the ELBO.

    Observation and reward terms are unit-variance Gaussian negative log likelihoods (0.5 · squared
    error, summed over observation dims, constants dropped); the KL is summed over the stochastic
    dims and clamped from below at ``free_nats`` per element or after averaging (``free_nats_mode``).
    """
    loss, parts, _ = elbo_and_states(model, obs, action, reward, config, generator, sample)
    return loss, parts


def low_precision(bf16: bool, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """With ``bf16`` (``TrainConfig.bf16``), autocast to bfloat16 (the matmuls; torch keeps its float32 ops float32),
    else nothing."""
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def elbo_and_states(model: RSSM, obs: Tensor, action: Tensor, reward: Tensor, config: TrainConfig,
                    generator: torch.Generator | None = None, sample: bool = True, ends: Ends | None = None,
                    ) -> tuple[Tensor, dict[str, Tensor], LatentState]:  # fmt: skip
    """``elbo`` and the detached filtered states ``[B, L]`` it observed (what further Q updates reuse). With
    ``ends`` (a model with a continuation head) every term averages over the real rows only, and the loss adds the
    continuation head's cross-entropy against 1 − terminal (``parts["cont_loss"]``)."""
    x = model.preprocess(obs, generator, dequantize=sample)
    if config.compile and config.fused:
        raise ValueError("compile and fused are two ways to run the observe loop: choose one")
    if config.bf16 and not config.fused:
        raise ValueError("bf16 runs in the fused update: set fused too")
    if config.compile:
        from world_model.learned.compiled import compiled_observe

        out = compiled_observe(model)(model.encoder(x), action, model.observe_noise(action, sample, generator))
    elif config.fused:
        from world_model.learned.fused import fused_observe

        with low_precision(config.bf16, x.device):
            embed = model.encoder(x).float()
        out = fused_observe(model, embed, action, model.observe_noise(action, sample, generator), bf16=config.bf16)
    else:
        out = model.observe(model.encoder(x), action, embedded=True, sample=sample, generator=generator)
    with low_precision(config.bf16, x.device):
        recon = model.decoder(out.states.features()).float()
        predicted_reward = model.reward(out.states).float()
    if ends is None:  # kept as written: runs without a continuation head stay bit for bit the same
        obs_nll = 0.5 * (recon - x).pow(2).flatten(2).sum(-1).mean()
        reward_nll = 0.5 * (predicted_reward - reward).pow(2).mean()
        kl = kl_divergence(out.posterior, out.prior).mean()
        kl_loss = kl_term(out.posterior, out.prior, config)
    else:
        m = ends.mask
        obs_nll = _mean(0.5 * (recon - x).pow(2).flatten(2).sum(-1), m)
        reward_nll = _mean(0.5 * (predicted_reward - reward).pow(2), m)
        kl = _mean(kl_divergence(out.posterior, out.prior), m)
        kl_loss = kl_term(out.posterior, out.prior, config, m)
    loss = obs_nll + config.reward_scale * reward_nll + config.kl_scale * kl_loss
    parts = {"loss": loss, "obs_nll": obs_nll, "reward_nll": reward_nll, "kl": kl}  # "loss": the world model's
    if ends is not None:
        cont = F.binary_cross_entropy_with_logits(model.continuation_logits(out.states), 1.0 - ends.terminal,
                                                  reduction="none")  # fmt: skip
        parts["cont_loss"] = _mean(cont, ends.mask)
        loss = loss + parts["cont_loss"]
        parts["loss"] = loss
    states = out.states.detach()
    if model.q_ensemble is not None:
        parts["value_loss"], parts["actor_loss"] = q_losses(model, states, action, reward, config, generator, ends)
        loss = loss + config.value_scale * parts["value_loss"]
    elif model.actor_head is not None:  # the actor's term is applied apart (train_step)
        if config.actor_value not in ACTOR_VALUES:
            raise ValueError(f"actor_value must be one of {ACTOR_VALUES}, got {config.actor_value!r}")
        data_value = config.actor_value == "data"
        parts["actor_loss"], imagined = actor_critic_losses(model, out.states.detach(), config, generator,
                                                            imagined_value=not data_value, ends=ends)  # fmt: skip
        parts["value_loss"] = (value_loss(model, out.states.detach(), reward, config, ends) if imagined is None
                               else imagined)  # fmt: skip
        loss = loss + config.value_scale * parts["value_loss"]
    elif model.v_ensemble is not None:
        parts["value_loss"] = v_ensemble_loss(model, states, reward, config, generator, ends)
        loss = loss + config.value_scale * parts["value_loss"]
    elif model.value_head is not None:  # minimized with the rest, reported apart (its scale is the return's)
        parts["value_loss"] = value_loss(model, out.states.detach(), reward, config, ends, action=action,
                                         generator=generator)  # fmt: skip
        loss = loss + config.value_scale * parts["value_loss"]
    return loss, parts, states


def q_losses(model: RSSM, states: LatentState, action: Tensor, reward: Tensor, config: TrainConfig,
             generator: torch.Generator | None = None, ends: Ends | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """TD-MPC2's Q and actor losses (``critic``) from the detached filtered states ``[B, L]`` of a batch.

    From ``q_starts`` starts s_t (t <= L − 1 − k, k = ``q_rollout``) the prior rolls out ŝ_{t+j} under the data's
    actions a_{t+j+1}, j < k, with sampled stochastic parts and no gradient. Each head's Q(ŝ_{t+j}, a_{t+j+1}) is
    regressed (two-hot cross-entropy) to r_{t+j+1} + γ · min of a random target pair at (s_{t+1+j}, π(s_{t+1+j})),
    the filtered next state and the actor's sampled action there; step j weighs ρ^j. The actor loss is minus the
    heads' mean Q at its sampled action on every ŝ, over the batch's mean |Q|, minus its entropy bonus. Only the
    Q heads may take the first loss's gradient and only the actor the second's (``train_step``). With ``ends``,
    no target bootstraps past a terminal row, and a step whose action row is padding counts in neither loss."""
    assert model.q_ensemble is not None and model.actor_head is not None, "needs the Q heads and the actor head"
    B, L = action.shape[:2]
    k = config.q_rollout
    if not 1 <= k < L:
        raise ValueError(f"q_rollout must be in [1, {L - 1}] for sequences of length {L}, got {k}")
    total = B * (L - k)
    flat = torch.arange(total, device=action.device)
    if 0 < config.q_starts < total:
        flat = torch.linspace(0, total - 1, config.q_starts, device=action.device).round().long()
    b, t = flat // (L - k), flat % (L - k)
    N, A, S = flat.shape[0], model.action_dim, model.stoch_size
    state_noise = torch.randn((k, N, S), generator=generator, device=action.device)
    action_noise = torch.randn((k, N, A), generator=generator, device=action.device)
    state = LatentState(states.deter[b, t], states.stoch[b, t])
    rolled, q_loss, weights = [], 0.0, []
    for j in range(k):
        taken = action[b, t + j + 1]
        with torch.no_grad():
            following = LatentState(states.deter[b, t + j + 1], states.stoch[b, t + j + 1])
            bootstrap = random_pair_min(model.q(following, model.policy(following, action_noise[j]), target=True),
                                        generator)  # fmt: skip
            if ends is not None:
                bootstrap = bootstrap * (1.0 - ends.terminal[b, t + j + 1])
            target = reward[b, t + j + 1] + model.q_discount * bootstrap
        logits = model.q_ensemble.logits(state.features(), taken)  # [K, N, bins]
        errors = two_hot_loss(logits, target.expand(logits.shape[:-1]))  # [K, N]
        real = None if ends is None else ends.mask[b, t + j + 1]
        per_head = errors.mean(-1) if real is None else (errors * real).sum(-1) / real.sum().clamp_min(1.0)
        q_loss = q_loss + config.q_rho**j * per_head.sum(0)
        rolled.append(state)
        weight = torch.full((N,), config.q_rho**j, device=action.device)
        weights.append(weight if real is None else weight * real)
        if j + 1 < k:
            with torch.no_grad():
                state = model.prior_step(state, taken, state_noise[j])
    q_loss = q_loss / k
    starts = LatentState(torch.cat([s.deter for s in rolled]), torch.cat([s.stoch for s in rolled]))
    gauss = model.policy_gaussian(starts)
    noise = torch.randn(gauss.mean.shape, generator=generator, device=action.device)
    q = model.q(starts, torch.tanh(gauss.mean + gauss.std * noise)).mean(0)  # [k N]
    scale = q.detach().abs().mean().clamp_min(1.0)
    w = torch.cat(weights)
    actor_loss = -(w * q).mean() / scale - config.actor_entropy * gauss.std.log().sum(-1).mean()
    return q_loss, actor_loss


def actor_critic_losses(model: RSSM, starts: LatentState, config: TrainConfig, generator: torch.Generator | None = None,
                        imagined_value: bool = True,
                        ends: Ends | None = None) -> tuple[Tensor, Tensor | None]:  # fmt: skip
    """Dreamer's actor and value losses from the (detached) filtered states ``starts [B, L]``.

    From every start the actor imagines ``actor_horizon`` decisions through the prior (sampled states, its own
    sampled actions); rewards and values along them give TD(λ) returns. The actor loss is minus their
    γ^t-weighted mean (its gradient flows back through the imagined dynamics, analytic as in Dreamer v1) minus
    the entropy bonus; the value loss regresses V on the detached imagined states to the detached returns.
    Without ``imagined_value`` (the value learns the data's return instead) the value loss is None.
    A model with a continuation head imagines episodes that end, as Dreamer's: the head's P(goes on) after each
    imagined state stops the λ-returns there and weighs step t by its product up to t, and with ``ends`` no
    imagination starts from padding or from a terminal row.
    Only the actor head may take the actor loss's gradient (``train_step`` keeps it from the world model and the
    value head, whose weights it reads)."""
    assert model.actor_head is not None and model.value_head is not None, "needs the actor and value heads"
    state = LatentState(*(x.reshape(-1, x.shape[-1]) for x in starts))
    total = state.deter.shape[0]
    if 0 < config.actor_starts < total:
        pick = torch.linspace(0, total - 1, config.actor_starts, device=state.deter.device).round().long()
        state = LatentState(state.deter[pick], state.stoch[pick])
    start_weight = None
    if ends is not None:  # [N, 1]: 1 where the start is a real row that did not end its episode
        start_weight = (ends.mask * (1.0 - ends.terminal)).reshape(-1)
        start_weight = (start_weight[pick] if 0 < config.actor_starts < total else start_weight)[:, None]
    H, N, A = config.actor_horizon, state.deter.shape[0], model.action_dim
    dev = state.deter.device
    action_noise = torch.randn((H, N, A), generator=generator, device=dev)
    state_noise = torch.randn((H, N, model.stoch_size), generator=generator, device=dev)
    deters, stochs, entropy = [state.deter], [state.stoch], []
    for t in range(H):
        gauss = model.policy_gaussian(state)
        entropy.append(gauss.std.log().sum(-1))
        action = torch.tanh(gauss.mean + gauss.std * action_noise[t])
        state = model.prior_step(state, action, state_noise[t])
        deters.append(state.deter)
        stochs.append(state.stoch)
    traj = LatentState(torch.stack(deters, 1), torch.stack(stochs, 1))  # [N, H + 1]
    reward = model.reward(traj)  # reward[:, t + 1] is the reward of the action that left state t
    value = model.value(traj)
    weights = config.value_discount ** torch.arange(H, device=dev, dtype=reward.dtype)
    if model.cont_head is None:  # kept as written: runs without a continuation head stay bit for bit the same
        returns = lambda_returns(reward, value, config.value_discount, config.value_lambda)  # [N, H]
        actor_loss = -(returns * weights).mean() - config.actor_entropy * torch.stack(entropy, 1).mean()
        if not imagined_value:
            return actor_loss, None
        detached = traj.detach()
        v = model.value(LatentState(detached.deter[:, :-1], detached.stoch[:, :-1]))
        return actor_loss, 0.5 * (v - returns.detach()).pow(2).mean()
    cont = torch.sigmoid(model.continuation_logits(traj.detach())).detach()  # [N, H + 1]: after each state
    returns = lambda_returns(reward, value, config.value_discount, config.value_lambda, cont)  # [N, H]
    alive = torch.cumprod(torch.cat([torch.ones_like(cont[:, :1]), cont[:, 1:H]], 1), 1)  # state t reached
    per_start = torch.ones_like(alive) if start_weight is None else start_weight.expand_as(alive)
    actor_loss = (-_mean(returns * weights * alive, per_start)
                  - config.actor_entropy * _mean(torch.stack(entropy, 1) * alive, per_start))  # fmt: skip
    if not imagined_value:
        return actor_loss, None
    detached = traj.detach()
    v = model.value(LatentState(detached.deter[:, :-1], detached.stoch[:, :-1]))
    return actor_loss, _mean(0.5 * (v - returns.detach()).pow(2) * alive, per_start)


def lambda_returns(reward: Tensor, value: Tensor, discount: float, lam: float, cont: Tensor | None = None) -> Tensor:
    """TD(λ) targets ``[B, L - 1]`` for the states 0..L-2 of sequences ``[B, L]``: G_{L-1} = V_{L-1} and
    G_t = r_{t+1} + γ((1 − λ) V_{t+1} + λ G_{t+1}), where r_{t+1} (``reward[:, t + 1]``) is the reward of the
    action that left state t (the episode layout of ``rssm``); ``cont [B, L]`` (1 − terminal) stops a return at the
    end of an episode."""
    B, L = reward.shape
    assert tuple(value.shape) == (B, L), f"value must be [B, L] = [{B}, {L}], got {list(value.shape)}"
    out = torch.empty(B, L - 1, dtype=value.dtype, device=value.device)
    g = value[:, -1]
    for t in range(L - 2, -1, -1):
        if cont is None:
            g = reward[:, t + 1] + discount * ((1.0 - lam) * value[:, t + 1] + lam * g)
        else:  # cont[:, t + 1] = 0: state t + 1 ended the episode, nothing follows it
            g = reward[:, t + 1] + discount * cont[:, t + 1] * ((1.0 - lam) * value[:, t + 1] + lam * g)
        out[:, t] = g
    return out


def value_loss(model: RSSM, states: LatentState, reward: Tensor, config: TrainConfig, ends: Ends | None = None,
               *, action: Tensor | None = None, generator: torch.Generator | None = None) -> Tensor:  # fmt: skip
    """0.5 · squared error of V(s_t) against its TD(λ) targets (no gradient through the targets), over the
    (detached) filtered states ``[B, L]`` of a training batch: the value of the policy that collected the data;
    with ``value_expectile`` τ ≠ 0.5, the τ-expectile loss instead (``expectile_loss``). With ``value_rollout`` k > 0
    the loss adds the same regression on the prior states k steps out (``value_rollout_loss``: the batch's
    ``action [B, L, A]`` and the noise's ``generator``)."""
    v = model.value(states)
    cont = None if ends is None else 1.0 - ends.terminal
    with torch.no_grad():
        target = lambda_returns(reward, v.detach(), config.value_discount, config.value_lambda, cont)
    if ends is not None:  # no return goes past a terminal row; padding counts nowhere
        loss = expectile_loss(target - v[:, :-1], config.value_expectile, ends.mask[:, 1:])
    elif config.value_expectile == 0.5:  # kept as written: 0.5-expectile runs stay bit for bit the same
        loss = 0.5 * (v[:, :-1] - target).pow(2).mean()
    else:
        loss = expectile_loss(target - v[:, :-1], config.value_expectile)
    if config.value_rollout:
        assert action is not None, "value_rollout needs the batch's actions"
        loss = loss + value_rollout_loss(model, states, action, target, config, generator, ends)
    return loss


def value_rollout_loss(model: RSSM, states: LatentState, action: Tensor, target: Tensor, config: TrainConfig,
                       generator: torch.Generator | None = None, ends: Ends | None = None) -> Tensor:  # fmt: skip
    """The value's regression on the kind of state the planner asks it about: from each filtered state s_t of
    ``states [B, L]`` (detached), k = ``value_rollout`` sampled prior steps under the data's actions a_{t+1..t+k},
    and V of the state reached regressed (the same expectile) to ``target [B, L - 1]``'s λ-return of the filtered state
    s_{t+k}. The world model takes no gradient. With ``ends``, a rollout that crosses an episode's end, or whose target
    is padding, counts nowhere."""
    k = config.value_rollout
    B, L = action.shape[:2]
    if not 0 < k < L - 1:
        raise ValueError(f"value_rollout must be in [1, {L - 2}] for sequences of {L}, got {k}")
    starts = L - 1 - k  # s_0 .. s_{L-2-k}: each lands on a state that has a target
    with torch.no_grad():
        state = LatentState(states.deter[:, :starts].reshape(B * starts, -1),
                            states.stoch[:, :starts].reshape(B * starts, -1))  # fmt: skip
        for j in range(1, k + 1):
            step_action = action[:, j : j + starts].reshape(B * starts, -1)
            noise = torch.randn(state.stoch.shape, generator=generator, dtype=state.stoch.dtype,
                                device=state.stoch.device)  # fmt: skip
            state = model.prior_step(state, step_action, noise)
    v = model.value(state).reshape(B, starts)
    error = target[:, k:] - v
    if ends is None:
        return expectile_loss(error, config.value_expectile)
    mask = ends.mask[:, k + 1 :]
    for j in range(1, k):  # s_{t+j} must not end its episode before the rollout reaches s_{t+k}
        mask = mask * (1.0 - ends.terminal[:, j : j + starts])
    return expectile_loss(error, config.value_expectile, mask)


def v_ensemble_loss(model: RSSM, states: LatentState, reward: Tensor, config: TrainConfig,
                    generator: torch.Generator | None = None, ends: Ends | None = None) -> Tensor:  # fmt: skip
    """The V ensemble's loss (``RSSMConfig.value_heads``) on the detached filtered states ``[B, L]``: each head's
    two-hot cross-entropy against TD(λ) targets bootstrapped by the minimum of a random pair of the slow target's
    heads, averaged over the heads. With ``value_expectile`` τ ≠ 0.5 each error is weighed 2|τ − 1(target < V_k)|, the
    expectile's asymmetry (1 at τ = 0.5). With ``ends`` no return goes past a terminal row and padding counts
    nowhere."""
    assert model.v_ensemble is not None and model.v_target is not None, "needs the V ensemble"
    features = states.features()
    logits = model.v_ensemble.logits(features)[:, :, :-1]  # [K, B, L - 1, BINS]
    with torch.no_grad():
        boot = random_pair_min(model.v_target(features), generator)  # [B, L]
        cont = None if ends is None else 1.0 - ends.terminal
        target = lambda_returns(reward, boot, config.value_discount, config.value_lambda, cont)  # [B, L - 1]
    ce = two_hot_loss(logits, target.expand(logits.shape[0], *target.shape))  # [K, B, L - 1]
    if config.value_expectile != 0.5:
        below = (target < two_hot_value(logits.detach())).to(ce.dtype)
        ce = ce * 2.0 * (config.value_expectile - below).abs()
    return _mean(ce.mean(0), None if ends is None else ends.mask[:, 1:])


def expectile_loss(error: Tensor, tau: float, mask: Tensor | None = None) -> Tensor:
    """Mean of |τ − 1(error < 0)| · error² (``error`` = target − prediction): the τ-expectile's regression loss;
    τ = 0.5 is half the squared error. With ``mask``, the mean over its real elements."""
    if not 0.0 < tau < 1.0:
        raise ValueError(f"value_expectile must be in (0, 1), got {tau}")
    weight = torch.where(error < 0, 1.0 - tau, tau)
    return _mean(weight * error.pow(2), mask)


def kl_term(posterior: Gaussian, prior: Gaussian, config: TrainConfig, mask: Tensor | None = None) -> Tensor:
    """The clamped KL of the loss, from Gaussians ``[B, L, S]`` (or any ``[*B, S]``).

    Its value is ``free_nats_clamp(KL, config)``; its gradient is 2α·∇clamp(KL(sg q ‖ p)) +
    2(1 − α)·∇clamp(KL(q ‖ sg p)), α = ``kl_balance`` (DreamerV2's KL balancing, scaled so that α = 0.5
    is exactly the plain KL's gradient)."""
    a = config.kl_balance
    to_prior = free_nats_clamp(kl_divergence(detach_gaussian(posterior), prior), config, mask)
    to_post = free_nats_clamp(kl_divergence(posterior, detach_gaussian(prior)), config, mask)
    # Both terms have the same value; subtracting one detached copy keeps the loss's value.
    return 2.0 * (a * to_prior + (1.0 - a) * to_post) - to_prior.detach()


def free_nats_clamp(kl: Tensor, config: TrainConfig, mask: Tensor | None = None) -> Tensor:
    """The scalar KL term from per-element KLs ``[*B]``: mean(max(KL, f)) (``step``) or max(mean KL, f)
    (``mean``), f = ``free_nats``; with ``mask [*B]`` the means are over its real elements."""
    f = config.free_nats
    if config.free_nats_mode == "step":
        return _mean(torch.clamp(kl, min=f), mask)
    if config.free_nats_mode == "mean":
        return torch.clamp(_mean(kl, mask), min=f)
    raise ValueError(f"free_nats_mode must be one of {FREE_NATS_MODES}, got {config.free_nats_mode!r}")


def train_config_from_dict(saved: Mapping[str, Any]) -> TrainConfig:
    """A checkpoint's TrainConfig; checkpoints from before ``free_nats_mode`` existed clamped the mean."""
    return TrainConfig(**{"free_nats_mode": "mean", **saved})


def detach_gaussian(g: Gaussian) -> Gaussian:
    return Gaussian(g.mean.detach(), g.std.detach())


def make_adam(model: RSSM, config: TrainConfig) -> Adam:
    """Adam over every parameter at ``lr``; with an actor head, its parameters in a second group at ``actor_lr``.
    With ``fused``, torch's fused Adam kernel (one pass over each parameter instead of several ops) through
    ``FusedAdam``, which steps bit for bit as ``torch.optim.Adam(fused=True)`` does."""
    if model.v_target is not None:  # not the V target
        groups: list[dict[str, Any]] = [{"params": [p for p in model.parameters() if p.requires_grad]}]
    elif model.actor_head is None:
        groups = [{"params": list(model.parameters())}]
    else:
        actor = {id(p) for p in model.actor_head.parameters()}
        rest = [p for p in model.parameters() if p.requires_grad and id(p) not in actor]  # not the Q target
        groups = [{"params": rest}, {"params": list(model.actor_head.parameters()), "lr": config.actor_lr}]
    if config.fused:
        return FusedAdam(groups, lr=config.lr, eps=config.eps)
    return torch.optim.Adam(groups, lr=config.lr, eps=config.eps)


def train_step(
    model: RSSM,
    optimizer: Adam,
    batch: Mapping[str, Any],
    config: TrainConfig,
    generator: torch.Generator | None = None,
) -> tuple[dict[str, float], bool]:
    """One update on ``batch``; returns the loss parts (and ``grad_norm``) and whether they were finite.

    Nothing is applied when they are not, so the weights stay the last good ones.
    """
    model.train()
    obs, action, reward = batch_tensors(model, batch)
    ends = batch_ends(model, batch)
    loss, parts, states = elbo_and_states(model, obs, action, reward, config, generator, ends=ends)
    values, finite = _apply(model, optimizer, loss, parts, config, model.model_parameters())
    if finite:
        _step_target(model, config)
    if config.value_updates > 1:
        check_value_updates(model, config.value_updates)
    for _ in range(config.value_updates - 1):  # value-only updates: the heads alone, on the same states
        value_update(model, optimizer, states, action, reward, config, generator, ends)
    return values, finite


def check_value_updates(model: RSSM, value_updates: int) -> None:
    """Value-only updates need heads that learn apart from the world model: Q heads (with their actor), the V
    ensemble, or the value head of a model without an actor (the actor's imagined value trains with the model)."""
    if model.q_ensemble is None and model.v_ensemble is None and (model.value_head is None or model.actor_head):
        raise ValueError(f"value_updates={value_updates} needs Q heads, V heads, or the value head without an actor")


def _step_target(model: RSSM, config: TrainConfig) -> None:
    """The Polyak step of whichever slow target the model has (its Q or V ensemble's), after a finite update."""
    if model.v_ensemble is not None:
        polyak(model.v_target, model.v_ensemble, config.value_tau)
    if model.q_ensemble is not None:
        polyak(model.q_target, model.q_ensemble, config.q_tau)


def value_update(model: RSSM, optimizer: Adam, states: LatentState, action: Tensor, reward: Tensor,
                 config: TrainConfig, generator: torch.Generator | None = None, ends: Ends | None = None) -> bool:
    """One update of the value heads alone on the detached filtered states ``[B, L]``, then their target's Polyak
    step: the Q heads and the actor (``q_losses``), the V ensemble (``v_ensemble_loss``), or the value head of a model
    without an actor (``value_loss``, its own live bootstrap). False (nothing applied) when a loss or gradient was not
    finite."""
    check_value_updates(model, 2)
    parts: dict[str, Tensor] = {}
    if model.q_ensemble is not None:
        loss, parts["actor_loss"] = q_losses(model, states, action, reward, config, generator, ends)
    elif model.v_ensemble is not None:
        loss = v_ensemble_loss(model, states, reward, config, generator, ends)
    else:
        loss = value_loss(model, states, reward, config, ends, action=action, generator=generator)
    _, ok = _apply(model, optimizer, config.value_scale * loss, parts, config, [])
    if ok:
        _step_target(model, config)
    return ok


def _apply(model: RSSM, optimizer: Adam, loss: Tensor, parts: dict[str, Tensor], config: TrainConfig,
           clipped: list[torch.nn.Parameter]) -> tuple[dict[str, float], bool]:  # fmt: skip
    """Backpropagate ``loss`` (and ``parts["actor_loss"]`` into the actor head alone), clip, and step when every
    part and gradient norm is finite; the parts as floats with ``grad_norm`` (of ``clipped``)."""
    optimizer.zero_grad(set_to_none=True)
    actor_grads = None
    if model.actor_head is not None:  # the actor's loss reads the world model and the value: only the actor takes it
        actor_grads = torch.autograd.grad(parts["actor_loss"], list(model.actor_head.parameters()))
    loss.backward()
    if actor_grads is not None:
        for param, grad in zip(model.actor_head.parameters(), actor_grads, strict=True):
            param.grad = grad
    # The heads' gradients are clipped on their own, so that they never scale the world model's.
    norm = torch.nn.utils.clip_grad_norm_(clipped, config.grad_clip) if clipped else loss.detach() * 0
    for head in (model.value_head, model.actor_head, model.q_ensemble, model.v_ensemble):
        if head is not None:
            torch.nn.utils.clip_grad_norm_(head.parameters(), config.grad_clip)
    names = [*parts, "grad_norm"]
    values = dict(zip(names, torch.stack([*[p.detach() for p in parts.values()], norm]).tolist(), strict=True))
    finite = all(math.isfinite(v) for v in values.values())
    if finite:
        optimizer.step()
    else:
        optimizer.zero_grad(set_to_none=True)
    return values, finite


@torch.no_grad()
def evaluate(
    model: RSSM,
    batches: Sequence[Mapping[str, Any]],
    reward_const: float,
    config: TrainConfig,
) -> dict[str, float]:
    """Validation metrics over fixed ``batches`` (means over every step of every sequence).

    * ``val_obs_mse``: per-dimension squared error of the decoded posterior mean, in model space
      (normalized proprio units / [-0.5, 0.5] pixels).
    * ``val_reward_mse``: one-step reward error from the posterior states.
    * ``val_reward_mse_openloop``: the last ``openloop_horizon`` rewards of each sequence predicted
      open loop (prior means) from the filtered state before them, under the true actions.
    * ``val_reward_mse_const`` / ``val_reward_mse_const_openloop``: the same steps predicted by the
      constant ``reward_const`` (the training mean): the baseline to beat.
    * ``val_loss``, ``val_kl``: the ELBO terms with posterior/prior means.

    For a model with a continuation head every mean is over the real rows only (not the sampler's padding after a
    short episode), and ``val_cont_loss`` adds the head's cross-entropy.
    """
    model.eval()
    H = config.openloop_horizon
    sums: dict[str, float] = {}
    for batch in batches:
        obs, action, reward = batch_tensors(model, batch)
        ends = batch_ends(model, batch)
        m = None if ends is None else ends.mask
        L = action.shape[1]
        if L <= H:
            raise ValueError(f"validation sequences need more than openloop_horizon={H} steps, got length {L}")
        x = model.preprocess(obs)
        out = model.observe(model.encoder(x), action, embedded=True, sample=False)
        pred = model.reward(out.states)
        start = out.states.at(L - H - 1)
        openloop = model.reward(model.imagine(start, action[:, L - H :], sample=False))
        kl_steps = kl_divergence(out.posterior, out.prior)
        obs_err = (model.decoder(out.states.features()) - x).pow(2)
        if ends is None:  # kept as written: models without a continuation head report as they always have
            reward_nll = 0.5 * (pred - reward).pow(2).mean()
            metrics = {
                "val_loss": 0.5 * obs_err.flatten(2).sum(-1).mean()
                + config.reward_scale * reward_nll
                + config.kl_scale * free_nats_clamp(kl_steps, config),
                "val_kl": kl_steps.mean(),
                "val_obs_mse": obs_err.mean(),
                "val_reward_mse": (pred - reward).pow(2).mean(),
                "val_reward_mse_openloop": (openloop - reward[:, L - H :]).pow(2).mean(),
                "val_reward_mse_const": (reward_const - reward).pow(2).mean(),
                "val_reward_mse_const_openloop": (reward_const - reward[:, L - H :]).pow(2).mean(),
            }
        else:
            tail = m[:, L - H :]
            cont = F.binary_cross_entropy_with_logits(model.continuation_logits(out.states), 1.0 - ends.terminal,
                                                      reduction="none")  # fmt: skip
            metrics = {
                "val_loss": 0.5 * _mean(obs_err.flatten(2).sum(-1), m)
                + config.reward_scale * (0.5 * _mean((pred - reward).pow(2), m))
                + config.kl_scale * free_nats_clamp(kl_steps, config, m)
                + _mean(cont, m),
                "val_kl": _mean(kl_steps, m),
                "val_obs_mse": _mean(obs_err.flatten(2).mean(-1), m),
                "val_reward_mse": _mean((pred - reward).pow(2), m),
                "val_reward_mse_openloop": _mean((openloop - reward[:, L - H :]).pow(2), tail),
                "val_reward_mse_const": _mean((reward_const - reward).pow(2), m),
                "val_reward_mse_const_openloop": _mean((reward_const - reward[:, L - H :]).pow(2), tail),
                "val_cont_loss": _mean(cont, m),
            }
        values = torch.stack(list(metrics.values())).tolist()
        for k, v in zip(metrics, values, strict=True):
            sums[k] = sums.get(k, 0.0) + v
    return {k: v / len(batches) for k, v in sums.items()}


def observation_stats(observations: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std ``[obs_dim]`` over every row of the given episodes ``[T_i, obs_dim]``."""
    stacked = np.concatenate([np.asarray(o, dtype=np.float64).reshape(len(o), -1) for o in observations], 0)
    return stacked.mean(0).astype(np.float32), stacked.std(0).astype(np.float32)


class Reseedable(Protocol):
    def reseed(self, seed: int) -> None: ...

    def sample(self) -> Mapping[str, Any]: ...


def block_seed(seed: int, block: int) -> int:
    """The sampler seed of batch block ``block`` of a run seeded ``seed`` (independent streams per block)."""
    return int(np.random.SeedSequence([int(seed), int(block)]).generate_state(1)[0])


class BlockSeededBatches(Iterator[Mapping[str, Any]]):
    """Batches from ``sampler`` such that batch i (0-based) depends only on ``(seed, i)``.

    The sampler is reseeded with ``block_seed(seed, i // block)`` at every multiple of ``block``;
    starting at ``start`` reseeds for its block and draws (and drops) the ``start % block`` batches
    before it, so a resumed run sees exactly the batches an uninterrupted one would.
    """

    def __init__(self, sampler: Reseedable, seed: int, block: int, start: int = 0) -> None:
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.sampler, self.seed, self.block = sampler, int(seed), int(block)
        self.index = start - start % block
        while self.index < start:
            next(self)

    def __next__(self) -> Mapping[str, Any]:
        if self.index % self.block == 0:
            self.sampler.reseed(block_seed(self.seed, self.index // self.block))
        self.index += 1
        return self.sampler.sample()


@dataclass
class TrainResult:
    """Where ``train`` stopped."""

    step: int
    """The last completed step."""
    stopped: bool
    """True when ``should_stop`` ended the loop before ``steps``."""
    skipped: int
    """Batches skipped for non-finite losses so far (cumulative, including ``skipped`` passed in)."""
    last: dict[str, float]
    """The last step's loss parts (empty if no step ran)."""


def train(
    model: RSSM,
    optimizer: Adam,
    batches: Iterator[Mapping[str, Any]],
    config: TrainConfig,
    *,
    steps: int,
    start_step: int = 0,
    generator: torch.Generator | None = None,
    eval_every: int = 0,
    evaluate_fn: Callable[[], dict[str, float]] | None = None,
    checkpoint_every: int = 0,
    save: Callable[[int, int], None] | None = None,
    on_metrics: Callable[[int, dict[str, float]], None] | None = None,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    skipped: int = 0,
) -> TrainResult:
    """Train from ``start_step`` until ``steps`` updates in total.

    After step s: ``on_step(s, parts)``; every ``eval_every`` steps and at the last one
    ``on_metrics(s, {"step", "loss", "obs_nll", "reward_nll", "kl", "grad_norm", "skipped",
    **evaluate_fn()})``; every ``checkpoint_every`` steps and at the last one ``save(s, skipped)``.
    ``should_stop()`` is polled before each step (e.g. set by SIGINT); the caller saves then.

    Raises:
        NonFiniteLossError: a non-finite step under ``on_nonfinite="stop"`` (nothing saved for it).
    """
    if config.on_nonfinite not in NONFINITE_POLICIES:
        raise ValueError(f"on_nonfinite must be one of {NONFINITE_POLICIES}, got {config.on_nonfinite!r}")
    step, last = start_step, {}
    for s in range(start_step + 1, steps + 1):
        if should_stop is not None and should_stop():
            return TrainResult(step, True, skipped, last)
        values, finite = train_step(model, optimizer, next(batches), config, generator)
        if not finite:
            if config.on_nonfinite == "stop":
                raise NonFiniteLossError(s, values)
            skipped += 1
        step, last = s, values
        if on_step is not None:
            on_step(s, values)
        if evaluate_fn is not None and on_metrics is not None and ((eval_every and s % eval_every == 0) or s == steps):
            on_metrics(s, {"step": s, **values, "skipped": skipped, **evaluate_fn()})
        if save is not None and ((checkpoint_every and s % checkpoint_every == 0) or s == steps):
            save(s, skipped)
    return TrainResult(step, False, skipped, last)
