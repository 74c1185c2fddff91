"""RSSM shapes and equivalences on real dm-control data (proprio and rendered pixels); the latent evaluator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.collect import random_policy, run_episode
from data.envs import make_env
from planner.protocols import Evaluator, RolloutEvaluator
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.networks import postprocess_pixels, preprocess_pixels
from world_model.learned.rssm import RSSM, Gaussian, LatentState, kl_divergence

H, D, S = 6, 16, 4


def episode(pixels: bool, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    env = make_env("cartpole-swingup", seed=seed, pixels=pixels, episode_steps=steps)
    return run_episode(env, random_policy(env, seed), seed=seed)


@pytest.fixture(scope="module")
def proprio_episode() -> dict[str, np.ndarray]:
    return episode(False, 160)  # 20 decisions, 21 rows


@pytest.fixture(scope="module")
def pixel_episode() -> dict[str, np.ndarray]:
    return episode(True, 64)  # 8 decisions, 9 rendered 64×64 frames


def tiny(obs_kind: str, obs_shape: tuple[int, ...], seed: int = 0) -> RSSM:
    torch.manual_seed(seed)
    return RSSM(obs_kind, obs_shape, 1, deter=D, stoch=S, hidden=16, layers=1, embed=16, depth=2).eval()


def sequences(ep: dict[str, np.ndarray], key: str, B: int) -> tuple[torch.Tensor, torch.Tensor]:
    obs = torch.from_numpy(ep[key])[None].expand(B, *ep[key].shape).clone()
    act = torch.from_numpy(ep["action"])[None].expand(B, *ep["action"].shape).clone()
    return obs, act


@pytest.mark.parametrize("kind", ["proprio", "pixels"])
def test_observe_imagine_decode_shapes(kind: str, proprio_episode: dict, pixel_episode: dict) -> None:
    ep, key = (proprio_episode, "obs") if kind == "proprio" else (pixel_episode, "pixels")
    assert key in ep and ep[key].dtype == (np.float32 if kind == "proprio" else np.uint8)
    obs_shape = ep[key].shape[1:]
    model = tiny(kind, obs_shape)
    B, L = 3, ep["action"].shape[0]
    obs, act = sequences(ep, key, B)
    out = model.observe(obs, act, model.initial_state(B), generator=torch.Generator().manual_seed(0))
    assert out.states.deter.shape == (B, L, D) and out.states.stoch.shape == (B, L, S)
    assert out.prior.mean.shape == out.posterior.std.shape == (B, L, S)
    assert (out.prior.std >= 0.1).all() and (out.posterior.std >= 0.1).all()
    assert out.last.deter.shape == (B, D) and torch.equal(out.last.deter, out.states.deter[:, -1])
    assert model.reward(out.states).shape == (B, L)
    decoded = model.decode(out.states)
    assert decoded.shape == ((B, L, *obs_shape) if kind == "proprio" else (B, L, 3, 64, 64))
    shown = model.to_observation(decoded)
    assert shown.shape == (B, L, *obs_shape)
    if kind == "pixels":
        assert shown.dtype == torch.uint8
    imagined = model.imagine(out.last, torch.rand(B, H, 1) * 2 - 1)
    assert imagined.deter.shape == (B, H, D) and imagined.stoch.shape == (B, H, S)
    assert model.reward(imagined).shape == (B, H)
    with pytest.raises(AssertionError, match=r"actions must be \[B, H, 1\]"):
        model.imagine(out.last, torch.zeros(B, H, 2))
    with pytest.raises(AssertionError, match="state must be"):
        model.imagine(model.initial_state(B + 1), torch.zeros(B, H, 1))


@pytest.mark.parametrize("kind", ["proprio", "pixels"])
def test_filter_step_matches_observe(kind: str, proprio_episode: dict, pixel_episode: dict) -> None:
    """Filtering online, step by step, gives the posterior means of observing the whole sequence."""
    ep, key = (proprio_episode, "obs") if kind == "proprio" else (pixel_episode, "pixels")
    model = tiny(kind, ep[key].shape[1:])
    obs, act = sequences(ep, key, 2)
    with torch.no_grad():
        out = model.observe(obs, act, sample=False)
        state = model.initial_state(2)
        for t in range(act.shape[1]):
            state = model.filter_step(state, act[:, t], obs[:, t])
    torch.testing.assert_close(state.deter, out.last.deter)
    torch.testing.assert_close(state.stoch, out.last.stoch)


def test_normalization_is_applied(proprio_episode: dict) -> None:
    model = tiny("proprio", proprio_episode["obs"].shape[1:])
    obs = torch.from_numpy(proprio_episode["obs"])
    model.set_normalization(obs.mean(0), obs.std(0))
    x = model.preprocess(obs)
    torch.testing.assert_close(x.mean(0), torch.zeros(x.shape[1]), atol=1e-4, rtol=0)
    torch.testing.assert_close(model.to_observation(x), obs, atol=1e-4, rtol=1e-4)


def test_pixel_preprocessing_is_5_bit(pixel_episode: dict) -> None:
    frames = torch.from_numpy(pixel_episode["pixels"])
    x = preprocess_pixels(frames)
    assert x.shape == (frames.shape[0], 3, 64, 64)
    levels = torch.unique(x)
    assert levels.min() >= -0.5 and levels.max() < 0.5 and len(levels) <= 32
    torch.testing.assert_close((x + 0.5) * 32, torch.round((x + 0.5) * 32))  # on the 1/32 grid
    noisy = preprocess_pixels(frames, torch.Generator().manual_seed(0), dequantize=True)
    assert ((noisy - x) >= 0).all() and ((noisy - x) < 1 / 32).all() and not torch.equal(noisy, x)
    back = postprocess_pixels(x).to(torch.int16)  # within one 8-value bin of the original frames
    assert (back - frames.to(torch.int16)).abs().max() <= 8


def test_kl_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    q = Gaussian(torch.randn(4, 5, generator=g), torch.rand(4, 5, generator=g) + 0.1)
    p = Gaussian(torch.randn(4, 5, generator=g), torch.rand(4, 5, generator=g) + 0.1)
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(*q), torch.distributions.Normal(*p)).sum(-1)
    torch.testing.assert_close(kl_divergence(q, p), ref)
    assert torch.allclose(kl_divergence(q, q), torch.zeros(4), atol=1e-6)


def test_batched_imagine_equals_per_candidate_loop() -> None:
    model = tiny("proprio", (5,))
    g = torch.Generator().manual_seed(1)
    N = 7
    start = LatentState(torch.randn(N, D, generator=g), torch.randn(N, S, generator=g))
    actions = torch.rand(N, H, 1, generator=g) * 2 - 1
    with torch.no_grad():
        batched = model.reward(model.imagine(start, actions, sample=False))
        looped = torch.stack(
            [model.reward(model.imagine(start.index(slice(i, i + 1)), actions[i : i + 1], sample=False))[0]
             for i in range(N)]
        )  # fmt: skip
        # Sampled rollouts: the same noise, drawn for the whole batch, reproduces each row.
        noisy = model.reward(model.imagine(start, actions, generator=torch.Generator().manual_seed(3)))
        noise = torch.randn((H, N, S), generator=torch.Generator().manual_seed(3))
        rows = []
        for i in range(N):
            state, rs = start.index(slice(i, i + 1)), []
            for t in range(H):
                deter = model._deter(state, actions[i : i + 1, t])
                prior = model._gaussian(model.prior_net(deter))
                state = LatentState(deter, prior.mean + prior.std * noise[t, i : i + 1])
                rs.append(model.reward(state)[0])
            rows.append(torch.stack(rs))
    torch.testing.assert_close(batched, looped)
    torch.testing.assert_close(noisy, torch.stack(rows))


def test_latent_evaluator_batches_envs_without_mixing_them() -> None:
    """[E, N, H, A] against E beliefs equals E separate evaluators, each env's belief with its own candidates."""
    model = tiny("proprio", (5,))
    g = torch.Generator().manual_seed(2)
    E, N = 3, 5
    beliefs = LatentState(torch.randn(E, D, generator=g) * 3, torch.randn(E, S, generator=g) * 3)
    cands = torch.rand(E, N, H, 1, generator=g) * 2 - 1
    ev = LatentEvaluator(model, beliefs, H, sample=False, discount=0.9)
    assert isinstance(ev, Evaluator) and isinstance(ev, RolloutEvaluator) and ev.shape == (H, 1)
    batched = ev.rollout(cands)
    assert batched.returns.shape == (E, N) and batched.rewards.shape == (E, N, H)
    assert batched.states.shape == (E, N, H, 5) and batched.stderr is None
    for e in range(E):
        single = LatentEvaluator(model, beliefs.index(slice(e, e + 1)), H, sample=False, discount=0.9)
        torch.testing.assert_close(batched.returns[e], single.evaluate(cands[e]))
        torch.testing.assert_close(batched.rewards[e], single.rollout(cands[e]).rewards)
        # Its rewards come from its own belief: the discounted sum of an explicit rollout.
        with torch.no_grad():
            rs = model.reward(model.imagine(beliefs.index([e] * N), cands[e], sample=False))
        torch.testing.assert_close(batched.returns[e], (rs * 0.9 ** torch.arange(H)).sum(-1))
    assert not torch.allclose(batched.returns[0], batched.returns[1])  # beliefs differ, so must returns
    with pytest.raises(ValueError, match="belief of batch 1"):
        ev.evaluate(cands[0])
    with pytest.raises(ValueError, match="candidates must be"):
        ev.evaluate(torch.zeros(N, H + 1, 1))


def test_latent_evaluator_particles_give_mean_and_stderr() -> None:
    model = tiny("proprio", (5,))
    belief = model.initial_state(1)
    cands = torch.rand(4, H, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    m = 16
    out = LatentEvaluator(model, belief, H, particles=m, seed=5).rollout(cands, decode=False)
    assert out.returns.shape == out.stderr.shape == (4,) and out.states is None
    # The same seed reproduces; the particle returns behind it are m single-particle rollouts in one batch.
    again = LatentEvaluator(model, belief, H, particles=m, seed=5).evaluate(cands)
    torch.testing.assert_close(out.returns, again)
    with torch.no_grad():
        gen = torch.Generator().manual_seed(5)
        reps = cands.repeat_interleave(m, 0)
        per = model.reward(model.imagine(belief.index([0] * len(reps)), reps, generator=gen)).sum(-1).reshape(4, m)
    torch.testing.assert_close(out.returns, per.mean(1))
    torch.testing.assert_close(out.stderr, per.std(1) / m**0.5)
    assert (out.stderr > 0).all()
    with pytest.raises(ValueError, match="needs sample=True"):
        LatentEvaluator(model, belief, H, particles=2, sample=False)


def test_pixel_evaluator_returns_decoded_frames(pixel_episode: dict) -> None:
    model = tiny("pixels", (64, 64, 3))
    obs, act = sequences(pixel_episode, "pixels", 1)
    with torch.no_grad():
        belief = model.observe(obs, act, sample=False).last
    out = LatentEvaluator(model, belief, H).rollout(torch.zeros(2, H, 1))
    assert out.states.shape == (2, H, 64, 64, 3) and out.states.dtype == torch.uint8
