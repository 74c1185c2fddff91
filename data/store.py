"""The episode store: one compressed ``.npz`` per finished episode plus ``meta.json``, written atomically.

Folder layout::

    DATA/meta.json                   DatasetMeta: task, action repeat, observation and action spec
    DATA/episode-000000-125.npz      episode index 0 (6+ digits), T = 125 decisions
    DATA/episode-000001-125.npz      ...

Each episode file holds three arrays with T + 1 rows (Dreamer's layout) and one flag::

    obs        [T+1, D]         float32   proprio vector        (or, for pixel datasets:)
    pixels     [T+1, H, W, 3]   uint8     HWC frames, 64×64 by default
    action     [T+1, A]         float32   within the action bounds
    reward     [T+1]            float32   summed over the action repeat
    terminated []               bool      the env itself ended the episode at its last row (e.g. Hopper fell);
                                          False when it was cut short (the step cap) or ran to its end

    row 0:      the reset observation, with a zero action and a zero reward
    row t > 0:  action[t] was taken after seeing observation t-1, earned reward[t],
                and led to observation t

so ``action[1:]`` are the T decisions and ``reward[1:].sum()`` is the episode's return. T counts
decisions; the episode covered ``T * action_repeat`` env steps.

Format versions (``DatasetMeta.version``): 2 added ``terminated``. Files without it (every file of a
version-1 dataset) read as ``terminated = False``; ``load`` always returns it, as a 0-d ``np.bool_``
array (``bool(ep["terminated"])``). Writers accept episodes with or without it (default False) and
always write it; a writer opening a version-1 dataset (``create_or_open``) raises its meta.json to the
current version, since its old files are valid ones of the new layout.

Writes are atomic: a hidden temp file in the same folder, fsync, then ``os.replace`` to the final
name under an advisory lock (so concurrent writers never pick the same index), or, for ``publish``
(an index the caller assigned, as parallel collection does), a hard link that fails if the name
exists, so nothing is ever overwritten; a writer killed
mid-write leaves at most a hidden ``.episode-*.tmp`` file, which every reader ignores. Files whose
names do not start with ``episode-`` (a README, the lock) are ignored; a file named
``episode-*.npz`` that is not a valid episode is an error naming it. ``EpisodeStore.open`` checks
names and array headers of every episode (cheap); ``load`` checks everything, including CRCs and
finite values.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from data import atomic
from data.spec import DatasetMeta

META_FILE = "meta.json"
LOCK_FILE = ".lock"
EPISODE_RE = re.compile(r"^episode-(\d{6,})-(\d+)\.npz$")
TERMINATED = "terminated"  # the optional 0-d bool array (format version 2)
# How far an action may lie outside its bounds (float32 rounding) before the file is refused.
_BOUND_TOL = 1e-5


class DatasetError(Exception):
    """A dataset folder or file is missing, malformed or inconsistent; the message names the file."""


class MetaMismatchError(DatasetError):
    """An existing dataset's meta.json differs from the one a writer asked for."""


class EpisodeEntry(NamedTuple):
    """One episode file as its name describes it."""

    index: int
    steps: int
    """T, decisions in the episode (its arrays have T + 1 rows)."""
    path: Path


def parse_episode_name(path: Path) -> tuple[int, int]:
    """``episode-000012-125.npz`` -> ``(12, 125)``; DatasetError for any other ``episode-*`` name."""
    m = EPISODE_RE.match(Path(path).name)
    if not m:
        raise DatasetError(f"{path}: not a valid episode file name (expected episode-NNNNNN-T.npz)")
    index, steps = int(m.group(1)), int(m.group(2))
    if steps < 1:
        raise DatasetError(f"{path}: episode has T = {steps} decisions; an episode needs at least 1")
    return index, steps


def list_episodes(root: Path) -> list[EpisodeEntry]:
    """Episodes in ``root`` by index, from their names only (nothing is opened)."""
    root = Path(root)
    entries = []
    try:
        names = os.listdir(root)
    except OSError as e:
        raise DatasetError(f"{root}: cannot list the dataset folder ({e.strerror})") from None
    for name in names:
        if name.startswith("episode-"):
            path = root / name
            entries.append(EpisodeEntry(*parse_episode_name(path), path))
    entries.sort()
    for a, b in zip(entries, entries[1:], strict=False):
        if a.index == b.index:
            raise DatasetError(f"{b.path}: episode index {b.index} is also used by {a.path.name}")
    return entries


# ---------------------------------------------------------------- reading and checking one file


def _fail(where: object, what: str) -> DatasetError:
    return DatasetError(f"{where}: {what}")


def _check_layout(
    specs: Mapping[str, tuple[tuple[int, ...], np.dtype]], meta: DatasetMeta | None, where: object, steps: int | None
) -> str:
    """Check array names, dtypes and shapes (``specs``: name -> (shape, dtype)); return the obs key.

    ``terminated``, if present, must be a 0-d bool; it is left out of the row checks.
    """
    if TERMINATED in specs:
        shape, dtype = specs[TERMINATED]
        if tuple(shape) != () or dtype != np.dtype(bool):
            raise _fail(where, f"{TERMINATED!r} must be a 0-d bool, got shape {list(shape)} {dtype}")
        specs = {k: v for k, v in specs.items() if k != TERMINATED}
    obs_keys = [k for k in ("obs", "pixels") if k in specs]
    if len(obs_keys) != 1:
        raise _fail(where, f"needs exactly one of 'obs' or 'pixels', found arrays {sorted(specs)}")
    obs_key = obs_keys[0]
    if meta is not None and obs_key != meta.obs_key:
        raise _fail(where, f"holds {obs_key!r} but the dataset's observations are {meta.obs_kind} ({meta.obs_key!r})")
    expected = {obs_key, "action", "reward"}
    if set(specs) != expected:
        extra, missing = sorted(set(specs) - expected), sorted(expected - set(specs))
        also = f"(and optionally {TERMINATED!r})"
        raise _fail(where, f"arrays must be {sorted(expected)} {also}; missing {missing}, unexpected {extra}")
    want = {"obs": (2, np.float32), "pixels": (4, np.uint8), "action": (2, np.float32), "reward": (1, np.float32)}
    for key in expected:
        shape, dtype = specs[key]
        ndim, want_dtype = want[key]
        if meta is not None and key == "action":
            ndim = 1 + len(meta.action_shape)
        if len(shape) != ndim or dtype != np.dtype(want_dtype):
            raise _fail(where, f"{key!r} must be {ndim}-d {np.dtype(want_dtype)}, got shape {list(shape)} {dtype}")
    rows = {specs[k][0][0] for k in expected}
    if len(rows) != 1:
        lengths = {k: specs[k][0][0] for k in sorted(expected)}
        raise _fail(where, f"arrays have different numbers of rows {lengths}")
    (n,) = rows
    if n < 2:
        raise _fail(where, f"has {n} row(s); an episode needs the reset row and at least one step")
    if steps is not None and n != steps + 1:
        raise _fail(where, f"file name says T = {steps} but the arrays hold {n} rows (T = {n - 1})")
    if obs_key == "pixels" and specs["pixels"][0][-1] != 3:
        raise _fail(where, f"'pixels' must be [T+1, H, W, 3], got {list(specs['pixels'][0])}")
    if meta is not None:
        if tuple(specs[obs_key][0][1:]) != meta.obs_shape:
            got = list(specs[obs_key][0][1:])
            raise _fail(where, f"observations have shape {got}, the dataset's are {list(meta.obs_shape)}")
        if tuple(specs["action"][0][1:]) != meta.action_shape:
            got = list(specs["action"][0][1:])
            raise _fail(where, f"actions have shape {got}, the dataset's are {list(meta.action_shape)}")
    return obs_key


def _check_values(arrays: Mapping[str, np.ndarray], obs_key: str, meta: DatasetMeta | None, where: object) -> None:
    for key in ("obs", "action", "reward"):
        if key in arrays and not np.isfinite(arrays[key]).all():
            bad = int(np.argwhere(~np.isfinite(arrays[key]))[0][0])
            raise _fail(where, f"{key!r} has a non-finite value (first at row {bad})")
    if np.any(arrays["action"][0] != 0) or arrays["reward"][0] != 0:
        raise _fail(where, "row 0 (the reset row) must have a zero action and a zero reward")
    if meta is not None:
        a = arrays["action"][1:].reshape(len(arrays["action"]) - 1, -1)
        low, high = np.asarray(meta.action_low), np.asarray(meta.action_high)
        if (a < low - _BOUND_TOL).any() or (a > high + _BOUND_TOL).any():
            raise _fail(where, f"actions outside the dataset's bounds [{low.tolist()}, {high.tolist()}]")


def _read_header(f: Any) -> tuple[tuple[int, ...], np.dtype, bool]:
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy format version {version}")
    return tuple(shape), np.dtype(dtype), fortran


def _read_file(path: Path, meta: DatasetMeta | None, data: bool) -> dict[str, np.ndarray]:
    """Open one episode file, check its layout (headers only) and, if ``data``, read and check its values."""
    # The name's T is checked against the arrays; a file renamed to something else is read as is.
    steps = parse_episode_name(path)[1] if path.name.startswith("episode-") else None
    try:
        with zipfile.ZipFile(path) as zf:
            members = {}
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    raise _fail(path, f"unexpected member {info.filename!r} (an episode holds only .npy arrays)")
                with zf.open(info) as f:
                    shape, dtype, _ = _read_header(f)
                members[info.filename[:-4]] = (info, shape, dtype)
            obs_key = _check_layout({k: (s, d) for k, (_, s, d) in members.items()}, meta, path, steps)
            if not data:
                return {}
            arrays = {}
            for key, (info, _, _) in members.items():
                with zf.open(info) as f:
                    arrays[key] = np.lib.format.read_array(f, allow_pickle=False)
                    if f.read():  # also reads to the member's end, which makes zipfile check its CRC
                        raise _fail(path, f"array {key!r} is followed by unexpected bytes")
    except DatasetError:
        raise
    except FileNotFoundError:
        raise _fail(path, "no such episode file") from None
    except Exception as e:  # zipfile, zlib and numpy raise a zoo of errors on truncated or tampered files
        raise _fail(path, f"unreadable or corrupt episode file ({type(e).__name__}: {e})") from None
    _check_values(arrays, obs_key, meta, path)
    arrays.setdefault(TERMINATED, np.array(False))  # a version-1 file: no termination recorded
    return arrays


def load_episode(path: Path, meta: DatasetMeta | None = None) -> dict[str, np.ndarray]:
    """Read and fully check one episode file (against ``meta`` when given); DatasetError names the file.

    The dict always holds ``terminated``, a 0-d ``np.bool_`` array (False for files written without it).
    """
    return _read_file(Path(path), meta, data=True)


def check_episode(episode: Mapping[str, np.ndarray], meta: DatasetMeta | None = None, where: str = "episode") -> None:
    """Check an in-memory episode dict against the layout (and ``meta``); DatasetError says what is wrong.

    ``terminated`` is optional (a bool or a 0-d bool array).
    """
    try:
        specs = {k: (tuple(np.shape(v)), np.asarray(v).dtype) for k, v in episode.items()}
    except Exception as e:
        raise _fail(where, f"not a mapping of arrays ({e})") from None
    obs_key = _check_layout(specs, meta, where, None)
    _check_values({k: np.asarray(v) for k, v in episode.items()}, obs_key, meta, where)


# ---------------------------------------------------------------- the store


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """An exclusive advisory lock on ``root/.lock`` (between processes and between threads)."""
    with open(root / LOCK_FILE, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _read_meta(root: Path) -> DatasetMeta:
    path = root / META_FILE
    try:
        return DatasetMeta.from_json(path.read_text())
    except FileNotFoundError:
        if not any(root.iterdir()):
            raise _fail(root, "empty folder, not a dataset (no meta.json)") from None
        raise _fail(path, "missing; this folder is not a dataset") from None
    except (OSError, UnicodeDecodeError) as e:
        raise _fail(path, f"cannot read ({e})") from None
    except (ValueError, TypeError) as e:
        raise _fail(path, f"not a valid dataset meta ({e})") from None


def _check_root(root: Path) -> None:
    if not root.exists():
        raise _fail(root, "no such dataset folder")
    if not root.is_dir():
        raise _fail(root, "not a folder")


class EpisodeStore:
    """A dataset folder of episodes sharing one :class:`DatasetMeta`.

    Use :meth:`open` (existing dataset) or :meth:`create_or_open` (writers). Listing is by file
    name and always fresh, so episodes appended by another process show up at once.
    """

    def __init__(self, root: Path, meta: DatasetMeta) -> None:
        self.root = Path(root)
        self.meta = meta

    @classmethod
    def open(cls, root: Path) -> EpisodeStore:
        """Open an existing dataset, checking meta.json and every episode's name and array headers."""
        root = Path(root)
        _check_root(root)
        store = cls(root, _read_meta(root))
        for entry in store.entries():
            _read_file(entry.path, store.meta, data=False)
        return store

    @classmethod
    def create_or_open(cls, root: Path, meta: DatasetMeta) -> EpisodeStore:
        """Open the dataset at ``root``, creating it with ``meta``; MetaMismatchError if its meta differs."""
        root = Path(root)
        if root.exists() and not root.is_dir():
            raise _fail(root, "not a folder")
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _fail(root, f"cannot create the dataset folder ({e.strerror})") from None
        try:
            with _locked(root):
                if not (root / META_FILE).exists():
                    if list_episodes(root):
                        raise _fail(root / META_FILE, "missing, but the folder holds episode files")
                    atomic.write_bytes(root / META_FILE, (json.dumps(meta.to_json(), indent=2) + "\n").encode())
        except OSError as e:
            raise _fail(root, f"cannot write to the dataset folder ({e.strerror})") from None
        store = cls.open(root)
        diff = store.meta.spec.differences(meta.spec)
        if not diff and store.meta.version < meta.version:  # an older layout whose files are valid newer ones
            with _locked(root):
                atomic.write_bytes(root / META_FILE, (json.dumps(meta.to_json(), indent=2) + "\n").encode())
            store = cls.open(root)
        if diff:
            raise MetaMismatchError(
                f"{root / META_FILE}: the dataset there ({store.meta.task}, {store.meta.obs_kind}) does not match "
                f"what was asked, existing vs asked: {'; '.join(diff)}; use another folder"
            )
        return store

    def entries(self) -> list[EpisodeEntry]:
        """``(index, T, path)`` of every episode, by index (from file names; nothing is opened)."""
        return list_episodes(self.root)

    def paths(self) -> list[Path]:
        """Episode files sorted by index."""
        return [e.path for e in self.entries()]

    def indices(self) -> list[int]:
        """Episode indices, sorted."""
        return [e.index for e in self.entries()]

    @property
    def num_episodes(self) -> int:
        return len(self.entries())

    @property
    def num_steps(self) -> int:
        """Decisions over all episodes (sum of T); times ``meta.action_repeat`` for env steps."""
        return sum(e.steps for e in self.entries())

    @property
    def num_env_steps(self) -> int:
        return self.num_steps * self.meta.action_repeat

    def path(self, index: int) -> Path:
        """The file of episode ``index``; DatasetError if there is none."""
        for e in self.entries():
            if e.index == index:
                return e.path
        raise _fail(self.root, f"no episode with index {index}")

    def load(self, i_or_path: int | Path | str) -> dict[str, np.ndarray]:
        """Episode by index (the number in its file name) or by path, fully checked against the meta."""
        path = self.path(int(i_or_path)) if isinstance(i_or_path, (int, np.integer)) else Path(i_or_path)
        return load_episode(path, self.meta)

    def verify(self) -> int:
        """Fully read and check every episode (CRCs, values); return how many there are."""
        entries = self.entries()
        for e in entries:
            load_episode(e.path, self.meta)
        return len(entries)

    def append(self, episode: Mapping[str, np.ndarray]) -> Path:
        """Check ``episode`` and write it as the next index, atomically; return its path.

        Floating arrays are cast to float32 first; anything else must already match the layout.
        """
        arrays = self._arrays(episode)
        steps = len(arrays["reward"]) - 1
        tmp = self._write_temp(arrays)
        try:
            with _locked(self.root):
                entries = self.entries()
                index = entries[-1].index + 1 if entries else 0
                path = self.root / f"episode-{index:06d}-{steps}.npz"
                os.replace(tmp, path)
            atomic.fsync_dir(self.root)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    def publish(self, episode: Mapping[str, np.ndarray], index: int) -> Path:
        """Write ``episode`` as episode ``index`` (chosen by the caller, e.g. a collection's driver), atomically.

        The file is written and fsynced under a hidden temp name, then hard-linked to its final name, which
        fails if that name exists: a retried episode (its worker died after publishing) finds its file there
        and returns it, and nothing is ever overwritten. Another file holding ``index`` is a DatasetError.
        """
        arrays = self._arrays(episode)
        steps = len(arrays["reward"]) - 1
        path = self.root / f"episode-{int(index):06d}-{steps}.npz"
        tmp = self._write_temp(arrays)
        try:
            with _locked(self.root):
                other = [e.path for e in self.entries() if e.index == int(index) and e.path != path]
                if other:
                    raise _fail(other[0], f"already holds episode index {index}")
                with contextlib.suppress(FileExistsError):
                    os.link(tmp, path)
            atomic.fsync_dir(self.root)
        finally:
            Path(tmp).unlink(missing_ok=True)
        return path

    def _write_temp(self, arrays: Mapping[str, np.ndarray]) -> str:
        """``arrays`` compressed into a hidden temp file in the folder, fsynced (every reader ignores it)."""
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=".episode-", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **arrays)
                f.flush()
                os.fchmod(f.fileno(), atomic.FILE_MODE)
                os.fsync(f.fileno())
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return tmp

    def _arrays(self, episode: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``episode``'s arrays, floats cast to float32, checked against the layout; ``terminated`` False if absent."""
        arrays = {}
        for k, v in episode.items():
            a = np.asarray(v)
            arrays[k] = a.astype(np.float32) if k != "pixels" and np.issubdtype(a.dtype, np.floating) else a
        arrays.setdefault(TERMINATED, np.array(False))
        check_episode(arrays, self.meta, where=f"episode for {self.root}")
        return arrays

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.root)!r}, task={self.meta.task!r}, episodes={self.num_episodes})"
