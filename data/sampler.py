"""Seeded fixed-length sequence chunks ``[B, L, ...]`` from an episode store.

A chunk is L consecutive rows of one episode (rows as in ``data.store``: row 0 is the reset
observation with a zero action). Starts are uniform over every valid start position of every
episode, so longer episodes are drawn proportionally more often. An episode with fewer than L rows
(one that ended early, e.g. Hopper falling) offers one start: the whole episode, padded at the end
to L rows (its last observation repeated, zero action and reward). Each batch says which rows are
real (``mask``) and where an episode terminated (``terminal``). For a dataset whose every episode has
at least L rows the draws are exactly those of the sampler before padding existed. The folder is
re-listed on every ``sample()`` (names only, cheap), so episodes appended meanwhile, by this or
another process, are drawn from the next batch on.

Memory: proprio episodes are cached once read (1M env steps of proprio is tens of MB); pixel
episodes are read on demand through a small LRU cache (``cache_episodes``), kept uint8. Each batch
reads every episode it needs once.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from .store import EpisodeEntry, EpisodeStore

DEFAULT_PIXEL_CACHE = 32  # pixel episodes kept in memory: 32 × 1001 × 64×64×3 B ≈ 390 MB
MIN_ROWS = 2  # the reset row and one step: the shortest episode a chunk can come from


class SequenceSampler:
    """Uniform random chunks of ``length`` rows, ``batch`` at a time, from ``store``.

    Args:
        store: the dataset.
        batch: chunks per sample (B).
        length: rows per chunk (L); an episode with fewer than L rows gives the whole episode, padded.
        seed: seeds the sampler's numpy Generator; the same seed and the same episodes give the same batches.
        episodes: restrict sampling to these episode indices (e.g. a train/validation split); they must
            exist. None: every episode, including ones appended later.
        cache_episodes: episodes kept in memory; None: all for proprio, ``DEFAULT_PIXEL_CACHE`` for pixels.
    """

    def __init__(
        self,
        store: EpisodeStore,
        batch: int,
        length: int,
        seed: int = 0,
        episodes: Sequence[int] | None = None,
        cache_episodes: int | None = None,
    ) -> None:
        for name, v in (("batch", batch), ("length", length)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        self.store = store
        self.batch = int(batch)
        self.length = int(length)
        self.obs_key = store.meta.obs_key
        self._rng = np.random.default_rng(seed)
        if cache_episodes is None:
            cache_episodes = None if store.meta.obs_kind == "proprio" else DEFAULT_PIXEL_CACHE
        self.cache_episodes = cache_episodes
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._restrict: frozenset[int] | None = None
        if episodes is not None:
            wanted = {int(i) for i in episodes}
            missing = sorted(wanted - set(store.indices()))
            if missing:
                raise ValueError(f"episodes {missing[:10]} are not in {store.root}")
            self._restrict = frozenset(wanted)
        self._eligible()  # fail now if there is no episode to draw from

    def reseed(self, seed: int) -> None:
        """Restart the sampler's random stream from ``seed`` (as if constructed with it); the cache is kept."""
        self._rng = np.random.default_rng(seed)

    def _eligible(self) -> list[EpisodeEntry]:
        """Episodes (by index) with at least ``MIN_ROWS`` rows, within the restriction."""
        entries = [
            e
            for e in self.store.entries()
            if e.steps + 1 >= MIN_ROWS and (self._restrict is None or e.index in self._restrict)
        ]
        if not entries:
            which = "the selected episodes" if self._restrict is not None else f"{self.store.root}"
            raise ValueError(f"no episode in {which} has the {MIN_ROWS} rows a chunk needs (T + 1 >= {MIN_ROWS})")
        return entries

    def _episode(self, entry: EpisodeEntry) -> dict[str, np.ndarray]:
        ep = self._cache.get(entry.index)
        if ep is None:
            ep = self.store.load(entry.path)
            self._cache[entry.index] = ep
            if self.cache_episodes is not None:
                while len(self._cache) > max(self.cache_episodes, 0):
                    self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(entry.index)
        return ep

    def sample(self) -> dict[str, torch.Tensor]:
        """``{obs|pixels: [B, L, *obs_shape], action: [B, L, *action_shape], reward: [B, L], mask: [B, L],
        terminal: [B, L]}``.

        ``mask`` (float32) is 1 for an episode's real rows and 0 for the padding after a short episode's end
        (where obs repeats its last row and action and reward are 0); ``terminal`` (float32) is 1 at the last
        row of an episode that terminated by itself (stored ``terminated``), if the chunk holds that row.
        """
        entries = self._eligible()
        # Valid start positions per episode: T + 2 - L, or 1 (the whole episode, padded) for one shorter than L.
        starts = np.array([max(e.steps + 2 - self.length, 1) for e in entries])
        flat = self._rng.integers(0, starts.sum(), size=self.batch)
        which = np.searchsorted(np.cumsum(starts), flat, side="right")
        offset = flat - np.concatenate([[0], np.cumsum(starts)[:-1]])[which]
        meta = self.store.meta
        out = {
            self.obs_key: np.empty((self.batch, self.length, *meta.obs_shape), dtype=meta.obs_dtype),
            "action": np.empty((self.batch, self.length, *meta.action_shape), dtype=np.float32),
            "reward": np.empty((self.batch, self.length), dtype=np.float32),
        }
        mask = np.ones((self.batch, self.length), dtype=np.float32)
        terminal = np.zeros((self.batch, self.length), dtype=np.float32)
        for w in np.unique(which):  # read each episode once per batch, however many chunks it gives
            ep = self._episode(entries[w])
            rows = entries[w].steps + 1
            last = rows - 1 if bool(ep.get("terminated", False)) else None
            for b in np.flatnonzero(which == w):
                s = int(offset[b])
                n = min(self.length, rows - s)  # real rows in this chunk: L, or all of a short episode
                for k, buf in out.items():
                    buf[b, :n] = ep[k][s : s + n]  # copied, so evicted episodes are not kept alive
                    if n < self.length:  # pad: the last observation held, zero action and reward
                        buf[b, n:] = ep[k][rows - 1] if k == self.obs_key else 0
                mask[b, n:] = 0.0
                if last is not None and s <= last < s + n:
                    terminal[b, last - s] = 1.0
        return {**{k: torch.from_numpy(v) for k, v in out.items()}, "mask": torch.from_numpy(mask),
                "terminal": torch.from_numpy(terminal)}  # fmt: skip

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        """Batches forever."""
        while True:
            yield self.sample()
