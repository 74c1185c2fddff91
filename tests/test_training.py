"""Training the RSSM on real random cartpole-swingup data; checkpoints; the latent evaluator driving CEM."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

import planner
from data.collect import episode_seeds, random_policy, run_episode
from data.envs import make_env
from data.sampler import SequenceSampler
from data.store import DatasetMeta, EpisodeStore
from world_model.learned.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import (
    BlockSeededBatches,
    NonFiniteLossError,
    TrainConfig,
    evaluate,
    make_adam,
    observation_stats,
    train,
)

MODEL = RSSMConfig(deter=32, stoch=8, hidden=32, layers=1, embed=32)
CONFIG = TrainConfig(batch=16, length=20, openloop_horizon=8)


def collect(root: Path, task: str, episodes: int, env_steps: int) -> EpisodeStore:
    env = make_env(task, episode_steps=env_steps)
    store = EpisodeStore.create_or_open(root, DatasetMeta.from_env(env))
    for i in range(episodes):
        init_seed, policy_seed = episode_seeds(0, i)
        store.append(run_episode(env, random_policy(env, policy_seed), seed=init_seed))
    return store


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> object:
    """Tiny models on a shared 2-core machine: one intra-op thread is many times faster than two contending."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> EpisodeStore:
    """6 random episodes of 200 env steps (25 decisions each); the last one is held out."""
    return collect(tmp_path_factory.mktemp("cartpole"), "cartpole-swingup", 6, 200)


def build(store: EpisodeStore, seed: int = 0) -> tuple[RSSM, float]:
    torch.manual_seed(seed)
    spec = store.meta.spec
    model = RSSM.from_config(MODEL, spec.obs_kind, spec.obs_shape, spec.action_dim)
    episodes = [store.load(i) for i in store.indices()[:-1]]
    mean, std = observation_stats([ep["obs"] for ep in episodes])
    model.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    return model, float(np.concatenate([ep["reward"] for ep in episodes]).mean())


@pytest.fixture(scope="module")
def trained(store: EpisodeStore) -> tuple[RSSM, float, list[dict]]:
    model, const = build(store)
    sampler = SequenceSampler(store, CONFIG.batch, CONFIG.length, episodes=store.indices()[:-1])
    val = SequenceSampler(store, 32, CONFIG.length, seed=1, episodes=store.indices()[-1:])
    val_batches = [val.sample() for _ in range(2)]
    records = []
    train(
        model, make_adam(model, CONFIG), BlockSeededBatches(sampler, 0, 100), CONFIG, steps=400,
        generator=torch.Generator().manual_seed(0), eval_every=100,
        evaluate_fn=lambda: evaluate(model, val_batches, const, CONFIG), on_metrics=lambda s, r: records.append(r),
    )  # fmt: skip
    return model.eval(), const, records


def test_trained_model_beats_constant_reward_baseline(trained: tuple) -> None:
    model, const, records = trained
    assert [r["step"] for r in records] == [100, 200, 300, 400]
    last = records[-1]
    for key in ("loss", "val_obs_mse", "val_reward_mse", "val_reward_mse_openloop", "val_reward_mse_const"):
        assert math.isfinite(last[key]), key
    # Held-out one-step reward error well below predicting the training mean.
    assert last["val_reward_mse"] < 0.5 * last["val_reward_mse_const"], last
    assert last["val_obs_mse"] < 0.5  # normalized units: predicting the mean would score ~1
    assert records[-1]["val_loss"] < records[0]["val_loss"]
    # The last openloop_horizon (8) rewards predicted open loop from the filtered state, under the true actions:
    # far better than the training mean over the same held-out windows.
    assert last["val_reward_mse_openloop"] < 0.5 * last["val_reward_mse_const_openloop"], last


def test_observation_stats() -> None:
    a, b = np.arange(6, dtype=np.float32).reshape(3, 2), np.ones((2, 2), np.float32)
    mean, std = observation_stats([a, b])
    both = np.concatenate([a, b])
    np.testing.assert_allclose(mean, both.mean(0), rtol=1e-6)
    np.testing.assert_allclose(std, both.std(0), rtol=1e-6)


def test_block_seeded_batches_resume_mid_block(store: EpisodeStore) -> None:
    def stream(start: int) -> BlockSeededBatches:
        return BlockSeededBatches(SequenceSampler(store, 4, 10, seed=99), seed=7, block=3, start=start)

    full = stream(0)
    reference = [next(full)["action"] for _ in range(8)]
    resumed = stream(5)
    for i in range(5, 8):
        torch.testing.assert_close(next(resumed)["action"], reference[i])
    assert not torch.equal(reference[0], reference[3])  # blocks have their own streams


def test_nonfinite_loss_stops_or_skips(store: EpisodeStore) -> None:
    model, _ = build(store)
    good = SequenceSampler(store, 4, 10).sample()
    bad = {**good, "reward": good["reward"].clone()}
    bad["reward"][0, 3] = float("nan")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = make_adam(model, CONFIG)
    with pytest.raises(NonFiniteLossError, match="non-finite loss at step 2"):
        train(model, opt, iter([good, bad, good]), CONFIG, steps=3, generator=torch.Generator())
    after_one = {k: v.clone() for k, v in model.state_dict().items()}
    assert any(not torch.equal(before[k], after_one[k]) for k in before)  # step 1 applied
    skip = TrainConfig(**{**CONFIG.__dict__, "on_nonfinite": "skip"})
    result = train(model, opt, iter([bad, good]), skip, steps=2, generator=torch.Generator())
    assert result.skipped == 1 and result.step == 2
    assert all(torch.isfinite(v).all() for v in model.state_dict().values())


def test_checkpoint_round_trip_and_refusals(trained: tuple, store: EpisodeStore, tmp_path: Path) -> None:
    model, _, _ = trained
    spec = store.meta.spec
    path = save_checkpoint(tmp_path, model, MODEL, spec, step=400, train_config=CONFIG)
    assert path == tmp_path / "latest.pt" and not list(tmp_path.glob(".*tmp"))
    loaded, loaded_spec = load_model(tmp_path, expect_task="cartpole-swingup", expect_obs_shape=spec.obs_shape)
    assert loaded_spec == spec and read_checkpoint(path)["step"] == 400
    batch = SequenceSampler(store, 2, 10, seed=3).sample()
    with torch.no_grad():
        a = model.reward(model.observe(batch["obs"], batch["action"], sample=False).states)
        b = loaded.reward(loaded.observe(batch["obs"], batch["action"], sample=False).states)
    assert torch.equal(a, b)
    torch.testing.assert_close(loaded.obs_std, model.obs_std)
    with pytest.raises(CheckpointError, match=r"'cartpole-swingup'.*'cheetah-run'"):
        load_model(tmp_path, expect_task="cheetah-run")
    with pytest.raises(CheckpointError, match=r"\[5\].*\[64, 64, 3\]"):
        load_model(path, expect_obs_shape=(64, 64, 3))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated.pt: unreadable or corrupt"):
        load_model(truncated)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_model(tmp_path / "missing")
    assert issubclass(CheckpointError, ValueError)


def test_latent_evaluator_drives_cem(trained: tuple, store: EpisodeStore) -> None:
    """CEM through the trained model finds plans the model rates above random ones, within the bounds."""
    model, _, _ = trained
    ep = store.load(store.indices()[-1])
    obs, act = torch.from_numpy(ep["obs"][None, :10]), torch.from_numpy(ep["action"][None, :10])
    with torch.no_grad():
        belief = model.observe(obs, act, sample=False).last
    H = 8
    evaluator = LatentEvaluator(model, belief, H, particles=2, seed=0)
    low, high = store.meta.action_low[0], store.meta.action_high[0]
    opt = planner.make_optimizer("cem", shape=evaluator.shape, low=low, high=high, seed=0,
                                 population=200, elites=20, iterations=5)  # fmt: skip
    result = planner.optimize(opt, evaluator)
    assert result.solution.shape == (H, 1) and result.evaluations == 1000
    assert (result.solution >= low).all() and (result.solution <= high).all()
    random_plans = torch.rand(200, H, 1, generator=torch.Generator().manual_seed(1)) * (high - low) + low
    scored = LatentEvaluator(model, belief, H, particles=8, seed=1)
    plan_return = scored.evaluate(result.solution[None])[0]
    assert plan_return > scored.evaluate(random_plans).mean() + 1.0, (plan_return, scored.evaluate(random_plans).mean())
    assert result.history[-1]["best_so_far"] >= result.history[0]["best"]


def test_pixel_elbo_trains_on_rendered_frames(tmp_path: Path) -> None:
    """The conv path end to end on real 64×64 renders: finite loss parts, an update, lower loss on the batch."""
    env = make_env("cartpole-swingup", pixels=True, episode_steps=96)  # 12 decisions, 13 frames
    store = EpisodeStore.create_or_open(tmp_path / "pixels", DatasetMeta.from_env(env))
    store.append(run_episode(env, random_policy(env, 0), seed=0))
    spec = store.meta.spec
    torch.manual_seed(0)
    model = RSSM.from_config(RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, depth=4), spec.obs_kind,
                             spec.obs_shape, spec.action_dim)  # fmt: skip
    config = TrainConfig(batch=2, length=10, openloop_horizon=4)
    batch = SequenceSampler(store, 2, 10).sample()
    assert batch["pixels"].shape == (2, 10, 64, 64, 3) and batch["pixels"].dtype == torch.uint8
    opt = make_adam(model, config)
    before = evaluate(model, [batch], 0.0, config)
    result = train(model, opt, iter([batch] * 15), config, steps=15, generator=torch.Generator().manual_seed(0))
    assert all(math.isfinite(v) for v in result.last.values()) and result.skipped == 0
    after = evaluate(model, [batch], 0.0, config)
    assert after["val_obs_mse"] < before["val_obs_mse"], (before, after)


def _gaussians() -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Posterior and prior means (leaves with gradients) and stds ``[4, 5, 6]``, the same every call."""
    g = torch.Generator().manual_seed(3)
    means = [torch.randn(4, 5, 6, generator=g).requires_grad_() for _ in range(2)]
    return means[0], means[1], torch.rand(4, 5, 6, generator=g) + 0.5, torch.rand(4, 5, 6, generator=g) + 0.5


def _kl_grads(config: TrainConfig) -> tuple[float, Tensor, Tensor]:
    from world_model.learned.rssm import Gaussian
    from world_model.learned.training import kl_term

    qm, pm, qs, ps = _gaussians()
    q, p = Gaussian(qm, qs), Gaussian(pm, ps)
    value = kl_term(q, p, config)
    value.backward()
    return float(value.detach()), qm.grad, pm.grad


def test_kl_balance_half_is_planets_clamped_kl_and_alpha_splits_the_gradient() -> None:
    from world_model.learned.rssm import Gaussian, kl_divergence

    value, gq, gp = _kl_grads(TrainConfig(free_nats=0.0, kl_balance=0.5))
    qm, pm, qs, ps = _gaussians()
    plain = kl_divergence(Gaussian(qm, qs), Gaussian(pm, ps)).mean()
    plain.backward()
    assert value == pytest.approx(float(plain.detach()), rel=1e-6)
    torch.testing.assert_close(gq, qm.grad)
    torch.testing.assert_close(gp, pm.grad)
    # α = 0.8: the same value; the prior gets 1.6x and the posterior 0.4x of the plain gradient.
    value8, gq8, gp8 = _kl_grads(TrainConfig(free_nats=0.0, kl_balance=0.8))
    assert value8 == pytest.approx(value, rel=1e-6)
    torch.testing.assert_close(gp8, 1.6 * pm.grad)
    torch.testing.assert_close(gq8, 0.4 * qm.grad)
    # Below the free nats nothing moves, balanced or not.
    for balance in (0.5, 0.8):
        v, gq0, gp0 = _kl_grads(TrainConfig(free_nats=1e6, kl_balance=balance))
        assert v == pytest.approx(1e6)
        assert float(gq0.abs().max()) == 0.0 and float(gp0.abs().max()) == 0.0
