"""data.sampler: shapes, chunk contents, seeding, coverage and weighting, new episodes, restriction, pixels,
short episodes padded (mask, terminal), and draws unchanged from the sampler before padding."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from data.sampler import SequenceSampler
from data.store import DatasetMeta, EpisodeStore

META = DatasetMeta("cartpole-swingup", 8, "proprio", (2,), (1,), (-1.0,), (1.0,))
PIXEL_META = DatasetMeta("cartpole-swingup", 8, "pixels", (4, 4, 3), (1,), (-1.0,), (1.0,))


def tagged(index: int, steps: int, meta: DatasetMeta = META) -> dict[str, np.ndarray]:
    """An episode whose every row says which episode and row it is: obs = (index, row), reward = row."""
    rows = np.arange(steps + 1, dtype=np.float32)
    action = (rows / 1000)[:, None].astype(np.float32)
    reward = rows.copy()
    if meta.obs_kind == "pixels":
        obs = np.zeros((steps + 1, *meta.obs_shape), np.uint8)
        obs[..., 0], obs[..., 1] = index, rows[:, None, None]
    else:
        obs = np.stack([np.full_like(rows, index), rows], axis=1)
    return {meta.obs_key: obs, "action": action, "reward": reward}


def make_store(root: Path, lengths: list[int], meta: DatasetMeta = META) -> EpisodeStore:
    store = EpisodeStore.create_or_open(root, meta)
    for i, steps in enumerate(lengths):
        store.append(tagged(i, steps, meta))
    return store


def test_shapes_and_chunks_are_consecutive_rows_of_one_episode(tmp_path: Path) -> None:
    store = make_store(tmp_path, [10, 20])
    batch = SequenceSampler(store, batch=16, length=5, seed=0).sample()
    assert set(batch) == {"obs", "action", "reward", "mask", "terminal"}
    assert batch["mask"].shape == batch["terminal"].shape == (16, 5)
    assert batch["mask"].dtype == batch["terminal"].dtype == torch.float32
    assert (batch["mask"] == 1).all() and (batch["terminal"] == 0).all()  # long episodes, none terminated
    assert batch["obs"].shape == (16, 5, 2) and batch["obs"].dtype == torch.float32
    assert batch["action"].shape == (16, 5, 1) and batch["action"].dtype == torch.float32
    assert batch["reward"].shape == (16, 5) and batch["reward"].dtype == torch.float32
    obs = batch["obs"].numpy()
    assert (obs[:, :, 0] == obs[:, :1, 0]).all()  # one episode per chunk
    assert (np.diff(obs[:, :, 1], axis=1) == 1).all()  # consecutive rows
    np.testing.assert_array_equal(batch["reward"].numpy(), obs[:, :, 1])  # reward row t with obs row t
    np.testing.assert_allclose(batch["action"].numpy()[..., 0], obs[:, :, 1] / 1000, rtol=1e-6)
    last_row = obs[:, -1, 1]
    limit = np.where(obs[:, 0, 0] == 0, 10, 20)
    assert (last_row <= limit).all()  # chunks never run past an episode's end


def test_same_seed_same_batches(tmp_path: Path) -> None:
    store = make_store(tmp_path, [10, 20, 30])
    a, b, c = (SequenceSampler(store, 8, 4, seed=s) for s in (1, 1, 2))
    for _ in range(3):
        x, y, z = a.sample(), b.sample(), c.sample()
        for k in x:
            assert torch.equal(x[k], y[k])
    assert not torch.equal(x["obs"], z["obs"])


def test_covers_all_episodes_weighted_by_valid_starts_short_ones_once(tmp_path: Path) -> None:
    store = make_store(tmp_path, [10, 2, 20, 4])  # with length 5, episode 1 (3 rows) is short: 1 start; ep 3 has 1
    sampler = SequenceSampler(store, batch=100, length=5, seed=0)
    drawn = np.concatenate([sampler.sample()["obs"][:, 0, 0].numpy() for _ in range(60)]).astype(int)
    counts = np.bincount(drawn, minlength=4)
    assert (counts > 0).all()
    starts = np.array([7, 1, 17, 1])  # T + 2 - L valid starts, at least 1
    np.testing.assert_allclose(counts / counts.sum(), starts / starts.sum(), atol=0.02)
    # every start position of every episode gets drawn
    firsts = {(int(o[0, 0]), int(o[0, 1])) for _ in range(30) for o in sampler.sample()["obs"].numpy()}
    assert firsts == {(e, s) for e, n in [(0, 7), (1, 1), (2, 17), (3, 1)] for s in range(n)}


def test_sees_episodes_appended_after_construction(tmp_path: Path) -> None:
    store = make_store(tmp_path, [6])
    sampler = SequenceSampler(store, batch=32, length=4, seed=0)
    assert set(sampler.sample()["obs"][:, 0, 0].tolist()) == {0.0}
    writer = EpisodeStore.open(tmp_path)  # another handle, as another process would have
    writer.append(tagged(1, 50))
    assert 1.0 in set(sampler.sample()["obs"][:, 0, 0].tolist())


def test_restriction_to_episode_indices(tmp_path: Path) -> None:
    store = make_store(tmp_path, [8, 8, 8, 8])
    sampler = SequenceSampler(store, batch=64, length=3, seed=0, episodes=[1, 3])
    store.append(tagged(4, 8))  # not in the selection, never drawn
    seen = {int(v) for _ in range(5) for v in sampler.sample()["obs"][:, 0, 0]}
    assert seen == {1, 3}
    with pytest.raises(ValueError, match=r"episodes \[7\] are not in"):
        SequenceSampler(store, batch=4, length=3, episodes=[1, 7])


def test_errors(tmp_path: Path) -> None:
    store = make_store(tmp_path, [3, 4])
    SequenceSampler(store, batch=4, length=10).sample()  # short episodes are padded, not refused
    empty = EpisodeStore.create_or_open(tmp_path / "empty", META)
    with pytest.raises(ValueError, match="no episode .* has the 2 rows"):
        SequenceSampler(empty, batch=4, length=10)
    with pytest.raises(ValueError, match="batch"):
        SequenceSampler(store, batch=0, length=2)
    with pytest.raises(ValueError, match="length"):
        SequenceSampler(store, batch=2, length=0)


def test_pixels_stay_uint8_with_a_bounded_cache(tmp_path: Path) -> None:
    store = make_store(tmp_path, [6, 7, 8, 9, 10], PIXEL_META)
    sampler = SequenceSampler(store, batch=12, length=4, seed=0, cache_episodes=2)
    it = iter(sampler)
    for _ in range(4):
        batch = next(it)
        assert batch["pixels"].shape == (12, 4, 4, 4, 3) and batch["pixels"].dtype == torch.uint8
        assert len(sampler._cache) <= 2
        px = batch["pixels"].numpy().astype(int)
        assert (np.diff(px[:, :, 0, 0, 1], axis=1) == 1).all()  # consecutive frames
        np.testing.assert_array_equal(batch["reward"].numpy(), px[:, :, 0, 0, 1])


def test_on_real_recorded_episodes(tmp_path: Path) -> None:
    from data.collect import random_policy, run_episode
    from data.envs import make_env

    env = make_env("cartpole-swingup", episode_steps=80)
    store = EpisodeStore.create_or_open(tmp_path, DatasetMeta.from_env(env))
    for s in range(2):
        store.append(run_episode(env, random_policy(env, s), seed=s))
    batch = SequenceSampler(store, batch=3, length=11, seed=0).sample()  # 10 decisions + reset row
    assert batch["obs"].shape == (3, 11, 5) and batch["action"].shape == (3, 11, 1)
    assert (batch["action"][:, 0] == 0).all() and (batch["reward"][:, 0] == 0).all()  # whole episodes: reset rows


def test_short_episodes_are_padded_with_mask_and_terminal(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    store.append({**tagged(0, 3), "terminated": True})  # 4 rows, ended by the env
    store.append(tagged(1, 2))  # 3 rows, cut short (not terminated)
    store.append({**tagged(2, 12), "terminated": True})  # 13 rows, ended by the env
    sampler = SequenceSampler(store, batch=256, length=6, seed=0)
    batch = sampler.sample()
    obs, action, reward = (batch[k].numpy() for k in ("obs", "action", "reward"))
    mask, terminal = batch["mask"].numpy(), batch["terminal"].numpy()
    ep = obs[:, 0, 0].astype(int)
    assert set(ep.tolist()) == {0, 1, 2}
    for b in range(len(ep)):
        if ep[b] == 2:  # long: 8 starts, unpadded; terminal only where the chunk holds row 12
            assert (mask[b] == 1).all()
            s = int(obs[b, 0, 1])
            np.testing.assert_array_equal(obs[b, :, 1], np.arange(s, s + 6))
            np.testing.assert_array_equal(terminal[b], (np.arange(s, s + 6) == 12).astype(np.float32))
            continue
        rows = 4 if ep[b] == 0 else 3
        assert obs[b, 0, 1] == 0  # one start: the whole episode
        np.testing.assert_array_equal(mask[b], (np.arange(6) < rows).astype(np.float32))
        np.testing.assert_array_equal(obs[b, :rows, 1], np.arange(rows))
        assert (obs[b, rows:] == obs[b, rows - 1]).all()  # the last observation held
        assert (action[b, rows:] == 0).all() and (reward[b, rows:] == 0).all()
        np.testing.assert_array_equal(reward[b, :rows], np.arange(rows))
        want = np.zeros(6, np.float32)
        if ep[b] == 0:
            want[rows - 1] = 1.0
        np.testing.assert_array_equal(terminal[b], want)
    counts = np.bincount(ep, minlength=3)
    np.testing.assert_allclose(counts / counts.sum(), np.array([1, 1, 8]) / 10, atol=0.06)


def _old_sample(rng: np.random.Generator, store: EpisodeStore, batch: int, length: int) -> dict[str, np.ndarray]:
    """The sampler's draw as it was before short episodes were padded (a copy of its ``sample()`` arithmetic)."""
    entries = [e for e in store.entries() if e.steps + 1 >= length]
    starts = np.array([e.steps + 2 - length for e in entries])
    flat = rng.integers(0, starts.sum(), size=batch)
    which = np.searchsorted(np.cumsum(starts), flat, side="right")
    offset = flat - np.concatenate([[0], np.cumsum(starts)[:-1]])[which]
    out = {k: [] for k in ("obs", "action", "reward")}
    for b in range(batch):
        ep = store.load(entries[which[b]].path)
        for k in out:
            out[k].append(ep[k][offset[b] : offset[b] + length])
    return {k: np.stack(v) for k, v in out.items()}


def _random_store(root: Path, lengths: list[int], seed: int) -> EpisodeStore:
    store = EpisodeStore.create_or_open(root, META)
    rng = np.random.default_rng(seed)
    for t in lengths:
        action = rng.uniform(-1, 1, size=(t + 1, 1)).astype(np.float32)
        reward = rng.normal(size=t + 1).astype(np.float32)
        action[0], reward[0] = 0, 0
        store.append({"obs": rng.normal(size=(t + 1, 2)).astype(np.float32), "action": action, "reward": reward})
    return store


def test_long_only_datasets_draw_exactly_the_old_chunks(tmp_path: Path) -> None:
    store = _random_store(tmp_path, [9, 30, 15, 50, 9], seed=1)  # every episode has >= L = 10 rows
    for seed in (0, 7):
        sampler, rng = SequenceSampler(store, batch=24, length=10, seed=seed), np.random.default_rng(seed)
        for _ in range(4):
            new, old = sampler.sample(), _old_sample(rng, store, 24, 10)
            for k in old:
                np.testing.assert_array_equal(new[k].numpy(), old[k])
            assert (new["mask"] == 1).all() and (new["terminal"] == 0).all()


OLD_SAMPLER_COMMIT = "8ac9d35c013a6856563cc805b02966435749e997"  # data/sampler.py before short episodes


def test_long_only_datasets_match_the_committed_old_sampler(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parent.parent
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("no git checkout to read the old sampler from")
    show = subprocess.run(["git", "show", f"{OLD_SAMPLER_COMMIT}:data/sampler.py"], cwd=root, capture_output=True,
                          text=True)  # fmt: skip
    if show.returncode:
        pytest.skip(f"commit {OLD_SAMPLER_COMMIT[:8]} not in this clone")
    path = tmp_path / "old_sampler.py"
    path.write_text(show.stdout)
    spec = importlib.util.spec_from_file_location("data._old_sampler", path)  # in package data: `.store` resolves
    old_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old_mod)
    store = _random_store(tmp_path / "d", [11, 40, 11, 25], seed=3)
    new, old = SequenceSampler(store, 16, 12, seed=5), old_mod.SequenceSampler(store, 16, 12, seed=5)
    for _ in range(5):
        a, b = new.sample(), old.sample()
        assert set(b) == {"obs", "action", "reward"}
        for k in b:
            assert torch.equal(a[k], b[k])
