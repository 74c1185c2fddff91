"""Where a learned model fails its planner: its imagination and its value against what really happened.

Given one real episode (observations, the actions that led to them, the rewards that came with them):

* ``open_loop_sums``: from the filtered belief at every decision t, imagine the H actions that were really
  executed next and sum the predicted rewards; beside it the H rewards that really came. A model that plans
  well predicts these sums without bias (``bias`` = predicted / true mean) and in the right order
  (``corr``). The reward MSE of training's validation hides a bias that halves every return the planner sees.
* ``value_calibration``: V(s_t) against the discounted return that really followed s_t (γ as the value was
  trained with), away from the episode's end where the real return is cut short.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from world_model.learned.rssm import RSSM, LatentState


@dataclass(frozen=True)
class Episode:
    """One real episode at the decision level: ``obs [T, *obs_shape]``, ``actions [T, A]`` (``actions[t]`` led to
    ``obs[t]``; row 0 is the reset's zero action) and ``rewards [T]`` (``rewards[t]`` came with ``obs[t]``)."""

    obs: Tensor
    actions: Tensor
    rewards: Tensor

    def __post_init__(self) -> None:
        T = self.obs.shape[0]
        assert self.actions.ndim == 2 and self.actions.shape[0] == T, (
            f"actions must be [T={T}, A], got {list(self.actions.shape)}")  # fmt: skip
        assert tuple(self.rewards.shape) == (T,), f"rewards must be [T={T}], got {list(self.rewards.shape)}"


def _corr(a: Tensor, b: Tensor) -> float:
    a, b = a.double() - a.double().mean(), b.double() - b.double().mean()
    den = float(a.norm() * b.norm())
    return float((a * b).sum()) / den if den > 0 else math.nan


@torch.no_grad()
def beliefs(model: RSSM, episode: Episode) -> LatentState:
    """The filtered beliefs ``[T]`` (posterior means) of every decision of ``episode``."""
    obs = episode.obs.to(model.device, torch.float32)[None]
    actions = episode.actions.to(model.device, torch.float32)[None]
    states = model.observe(obs, actions, sample=False).states
    return LatentState(states.deter[0], states.stoch[0])


@torch.no_grad()
def open_loop_sums(model: RSSM, episode: Episode, horizon: int, particles: int = 0,
                   seed: int = 0) -> tuple[Tensor, Tensor]:  # fmt: skip
    """``(predicted [W], true [W])`` reward sums over the next ``horizon`` decisions from each of the W =
    T - horizon beliefs; the prior's mean path (``particles`` 0) or the mean over that many sampled paths."""
    T, H = episode.obs.shape[0], int(horizon)
    assert 1 <= H < T, f"horizon must be in [1, {T - 1}] for an episode of {T} decisions, got {H}"
    W = T - H
    start = beliefs(model, episode).index(slice(0, W))
    acts = episode.actions.to(model.device, torch.float32)
    plans = torch.stack([acts[t + 1 : t + 1 + H] for t in range(W)])  # [W, H, A]
    if particles == 0:
        predicted = model.reward(model.imagine(start, plans, sample=False)).sum(-1)
    else:
        g = torch.Generator(device=model.device).manual_seed(seed)
        m = int(particles)
        rep = LatentState(*(x.repeat_interleave(m, 0) for x in start))
        states = model.imagine(rep, plans.repeat_interleave(m, 0), sample=True, generator=g)
        predicted = model.reward(states).sum(-1).reshape(W, m).mean(1)
    rewards = episode.rewards.to(torch.float32)
    true = torch.stack([rewards[t + 1 : t + 1 + H].sum() for t in range(W)])
    return predicted.cpu(), true


def open_loop_summary(predicted: Tensor, true: Tensor) -> dict[str, float]:
    """Means, ``bias`` (predicted / true mean; nan when nothing was earned), ``corr`` and RMSE of the sums."""
    tm, pm = float(true.mean()), float(predicted.mean())
    return {"true_mean": tm, "predicted_mean": pm, "bias": pm / tm if tm > 0 else math.nan,
            "corr": _corr(predicted, true), "rmse": float(((predicted - true) ** 2).mean().sqrt())}  # fmt: skip


@torch.no_grad()
def value_calibration(model: RSSM, episode: Episode, discount: float, tail: int) -> dict[str, float]:
    """V(s_t) (with Q heads, Q(s_t, π(s_t))) against the real discounted return after s_t,
    Σ_k γ^k r_{t+1+k}, for the decisions at least ``tail`` before the episode's end (γ^tail of the return is cut
    short there); ``ratio`` is value_mean / return_mean (nan where nothing was earned)."""
    T = episode.obs.shape[0]
    assert 0 <= tail < T - 1, f"tail must be in [0, {T - 2}] for an episode of {T} decisions, got {tail}"
    v = model.terminal_value(beliefs(model, episode)).cpu().double()
    r = episode.rewards.double()
    after = torch.zeros(T, dtype=torch.float64)  # after[t] = r_{t+1} + γ after[t+1]
    for t in range(T - 2, -1, -1):
        after[t] = r[t + 1] + discount * after[t + 1]
    n = T - tail
    v, after = v[:n], after[:n]
    ratio = float(v.mean() / after.mean()) if float(after.mean()) > 0 else math.nan
    return {"value_mean": float(v.mean()), "return_mean": float(after.mean()), "ratio": ratio,
            "corr": _corr(v, after),
            "value_std": float(v.std()), "return_std": float(after.std())}  # fmt: skip
