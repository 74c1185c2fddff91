"""data.store: round trip, atomic writes under failure and SIGKILL, corrupt files, metadata checks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import HANG_S

from data import store as store_mod
from data.spec import FORMAT_VERSION
from data.store import DatasetError, DatasetMeta, EpisodeStore, MetaMismatchError, load_episode

ROOT = Path(__file__).resolve().parent.parent
META = DatasetMeta("cartpole-swingup", 8, "proprio", (3,), (2,), (-1.0, -1.0), (1.0, 1.0))
PIXEL_META = DatasetMeta("cartpole-swingup", 8, "pixels", (8, 8, 3), (2,), (-1.0, -1.0), (1.0, 1.0))


def episode(steps: int, seed: int = 0, meta: DatasetMeta = META) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    action = rng.uniform(-1, 1, size=(steps + 1, *meta.action_shape)).astype(np.float32)
    reward = rng.normal(size=steps + 1).astype(np.float32)
    action[0], reward[0] = 0, 0
    if meta.obs_kind == "pixels":
        obs = rng.integers(0, 256, size=(steps + 1, *meta.obs_shape), dtype=np.uint8)
    else:
        obs = rng.normal(size=(steps + 1, *meta.obs_shape)).astype(np.float32)
    return {meta.obs_key: obs, "action": action, "reward": reward}


def visible(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name.startswith("episode-"))


def test_round_trip(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path / "d", META)
    eps = [episode(5, 0), episode(7, 1)]
    paths = [store.append(e) for e in eps]
    assert [p.name for p in paths] == ["episode-000000-5.npz", "episode-000001-7.npz"]
    (tmp_path / "d" / "README.md").write_text("notes")  # non-episode files are ignored
    again = EpisodeStore.open(tmp_path / "d")
    assert again.meta == META and again.paths() == paths and again.indices() == [0, 1]
    assert (again.num_episodes, again.num_steps, again.num_env_steps) == (2, 12, 96)
    for i, e in enumerate(eps):
        for got in (again.load(i), again.load(paths[i]), load_episode(paths[i])):
            assert set(got) == {*e, "terminated"}  # written without it: False
            assert got["terminated"].shape == () and got["terminated"].dtype == np.bool_ and not got["terminated"]
            for k in e:
                np.testing.assert_array_equal(got[k], e[k])
                assert got[k].dtype == e[k].dtype
    # float64 input is cast to the layout's float32
    e64 = {k: v.astype(np.float64) for k, v in episode(3, 2).items()}
    assert store.load(store.append(e64))["obs"].dtype == np.float32


def test_pixel_round_trip(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, PIXEL_META)
    e = episode(4, meta=PIXEL_META)
    got = store.load(store.append(e))
    assert got["pixels"].dtype == np.uint8 and got["pixels"].shape == (5, 8, 8, 3)
    np.testing.assert_array_equal(got["pixels"], e["pixels"])
    with pytest.raises(DatasetError, match="'pixels' must be 4-d uint8"):
        store.append({**e, "pixels": e["pixels"].astype(np.float32)})


def test_meta_json_round_trip_and_validation() -> None:
    assert DatasetMeta.from_json(META.to_json()) == META
    assert DatasetMeta.from_json(json.dumps(META.to_json())) == META
    with pytest.raises(ValueError, match="unknown fields"):
        DatasetMeta.from_json({**META.to_json(), "colour": 1})
    with pytest.raises(ValueError, match="obs_kind"):
        replace(META, obs_kind="voxels")
    with pytest.raises(ValueError, match="newer"):
        replace(META, version=99)
    with pytest.raises(ValueError, match="action_low"):
        replace(META, action_low=(-1.0,))


def test_from_env_matches_the_env() -> None:
    from data.envs import make_env

    env = make_env("cheetah-run", episode_steps=8)
    meta = DatasetMeta.from_env(env)
    assert meta == DatasetMeta("cheetah-run", 4, "proprio", (17,), (6,), (-1.0,) * 6, (1.0,) * 6)
    assert DatasetMeta.from_json(json.loads(json.dumps(meta.to_json()))) == meta


def test_mismatched_meta_is_refused(tmp_path: Path) -> None:
    EpisodeStore.create_or_open(tmp_path, META).append(episode(3))
    assert EpisodeStore.create_or_open(tmp_path, META).num_episodes == 1  # same meta: reopened
    for other in [
        replace(META, task="cheetah-run"),
        replace(META, action_repeat=4),
        replace(META, obs_shape=(4,)),
        PIXEL_META,
        replace(META, action_high=(1.0, 2.0)),
    ]:
        with pytest.raises(MetaMismatchError, match="meta.json: the dataset there .* does not match"):
            EpisodeStore.create_or_open(tmp_path, other)
    assert json.loads((tmp_path / "meta.json").read_text()) == META.to_json()  # untouched


def test_bad_folders(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset folder"):
        EpisodeStore.open(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        EpisodeStore.open(tmp_path / "file")
    with pytest.raises(DatasetError, match="not a folder"):
        EpisodeStore.create_or_open(tmp_path / "file", META)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty folder"):
        EpisodeStore.open(tmp_path / "empty")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "README").write_text("x")
    with pytest.raises(DatasetError, match="other/meta.json: missing"):
        EpisodeStore.open(tmp_path / "other")
    (tmp_path / "other" / "meta.json").write_text("{not json")
    with pytest.raises(DatasetError, match="meta.json: not a valid dataset meta"):
        EpisodeStore.open(tmp_path / "other")
    # episodes without a meta.json are not adopted
    src = EpisodeStore.create_or_open(tmp_path / "src", META).append(episode(2))
    (tmp_path / "orphans").mkdir()
    src.rename(tmp_path / "orphans" / src.name)
    with pytest.raises(DatasetError, match="missing, but the folder holds episode files"):
        EpisodeStore.create_or_open(tmp_path / "orphans", META)


def test_invalid_episodes_are_refused_and_nothing_is_written(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    good = episode(4)
    bad = {
        "missing key": {k: v for k, v in good.items() if k != "reward"},
        "extra key": {**good, "extra": good["reward"]},
        "wrong obs dim": {**good, "obs": np.zeros((5, 4), np.float32)},
        "wrong length": {**good, "reward": good["reward"][:-1]},
        "nan": {**good, "reward": np.r_[good["reward"][:-1], np.nan].astype(np.float32)},
        "nonzero row 0": {**good, "reward": np.r_[1.0, good["reward"][1:]].astype(np.float32)},
        "out of bounds": {**good, "action": np.r_[good["action"][:-1], [[3.0, 0.0]]].astype(np.float32)},
        "no steps": {k: v[:1] for k, v in good.items()},
        "pixels in a proprio dataset": {
            "pixels": np.zeros((5, 8, 8, 3), np.uint8),
            **{k: good[k] for k in ("action", "reward")},
        },
    }
    for what, ep in bad.items():
        with pytest.raises(DatasetError):
            store.append(ep)
            pytest.fail(f"accepted an episode with {what}")
    assert visible(tmp_path) == [] and [p.name for p in tmp_path.iterdir() if p.suffix == ".tmp"] == []


def test_failed_write_leaves_no_visible_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    store.append(episode(3))

    def half_write(f, **arrays):
        f.write(b"PK\x03\x04" + b"\0" * 1000)  # the start of a zip, then the disk "fills up"
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store_mod.np, "savez_compressed", half_write)
    with pytest.raises(OSError, match="No space"):
        store.append(episode(3, 1))
    monkeypatch.undo()
    assert visible(tmp_path) == ["episode-000000-3.npz"]
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())  # the temp file was removed
    assert store.append(episode(3, 2)).name == "episode-000001-3.npz"
    assert EpisodeStore.open(tmp_path).num_episodes == 2


def test_writer_killed_mid_write_leaves_no_visible_file(tmp_path: Path) -> None:
    # A real SIGKILL halfway through writing: no cleanup handler runs, the temp file stays behind.
    code = textwrap.dedent(
        f"""
        import os, signal, sys
        import numpy as np
        from data import store as s
        from test_store import META, episode
        st = s.EpisodeStore.create_or_open({str(tmp_path)!r}, META)
        st.append(episode(3))
        real = np.savez_compressed
        def killed(f, **arrays):
            real(f, **arrays)
            f.truncate(f.tell() // 2)
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        s.np.savez_compressed = killed
        st.append(episode(200, 1))
        """
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_S,
                         cwd=Path(__file__).parent)  # test_store importable from the tests' folder
    assert run.returncode == -signal.SIGKILL, run.stderr
    assert any(p.name.endswith(".tmp") for p in tmp_path.iterdir())  # it really died mid-write
    assert visible(tmp_path) == ["episode-000000-3.npz"]
    store = EpisodeStore.open(tmp_path)
    assert store.num_episodes == 1 and store.load(0)["reward"].shape == (4,)
    assert store.append(episode(2)).name == "episode-000001-2.npz"


def test_truncated_file_names_the_file(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    path = store.append(episode(100))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    for load in (lambda: EpisodeStore.open(tmp_path), lambda: load_episode(path), lambda: store.load(0)):
        with pytest.raises(DatasetError, match=f"{path.name}: unreadable or corrupt"):
            load()


def test_tampered_file_names_the_file(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    path = store.append(episode(300))
    data = bytearray(path.read_bytes())
    for offset in (len(data) // 3, len(data) // 2):  # inside the compressed arrays
        tampered = data.copy()
        tampered[offset] ^= 0xFF
        path.write_bytes(bytes(tampered))
        with pytest.raises(DatasetError, match=f"{path.name}: unreadable or corrupt"):
            store.load(0)


def test_bad_episode_names_and_contents(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    path = store.append(episode(5))
    wrong_t = path.with_name("episode-000000-6.npz")
    path.rename(wrong_t)
    with pytest.raises(DatasetError, match="episode-000000-6.npz: file name says T = 6 but the arrays hold 6 rows"):
        EpisodeStore.open(tmp_path)
    wrong_t.rename(path)
    (tmp_path / "episode-notes.npz").write_bytes(b"")
    with pytest.raises(DatasetError, match="episode-notes.npz: not a valid episode file name"):
        EpisodeStore.open(tmp_path)
    (tmp_path / "episode-notes.npz").unlink()
    (tmp_path / "episode-000000-9.npz").write_bytes(path.read_bytes())
    with pytest.raises(DatasetError, match="episode index 0 is also used"):
        store.paths()
    (tmp_path / "episode-000000-9.npz").unlink()
    # an npz with the wrong contents under a valid name
    np.savez_compressed(tmp_path / "episode-000001-5.npz", obs=np.zeros((6, 3)), action=np.zeros((6, 2)))
    with pytest.raises(DatasetError, match="episode-000001-5.npz: .*missing \\['reward'\\]"):
        EpisodeStore.open(tmp_path)


def test_concurrent_appends_get_distinct_indices(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    threads = [threading.Thread(target=lambda s=s: [store.append(episode(2, s)) for _ in range(5)]) for s in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.indices() == list(range(15))
    assert os.stat(store.paths()[0]).st_mode & 0o044  # published files are readable by others, not 0600


def test_terminated_round_trip_and_checks(tmp_path: Path) -> None:
    store = EpisodeStore.create_or_open(tmp_path, META)
    for flag in (True, np.True_, np.array(True), False, np.array(False)):
        got = store.load(store.append({**episode(3), "terminated": flag}))
        assert got["terminated"].shape == () and got["terminated"].dtype == np.bool_
        assert bool(got["terminated"]) == bool(flag)
    path = store.publish({**episode(2), "terminated": True}, 10)
    assert bool(load_episode(path)["terminated"]) and bool(load_episode(path, META)["terminated"])
    assert bool(store.load(store.publish(episode(2), 11))["terminated"]) is False  # absent: False
    with np.load(path) as z:
        assert sorted(z.files) == ["action", "obs", "reward", "terminated"]
    for bad in (1, np.array([True]), np.array(1.0), "yes"):
        with pytest.raises(DatasetError, match="'terminated' must be a 0-d bool"):
            store.append({**episode(3), "terminated": bad})
    store_mod.check_episode({**episode(3), "terminated": True}, META)
    store_mod.check_episode(episode(3), META)
    assert store.verify() == 7


def _write_version_1(root: Path, steps: list[int]) -> list[dict[str, np.ndarray]]:
    """A dataset as the format-1 code wrote it: meta version 1, episode files without ``terminated``."""
    root.mkdir()
    (root / "meta.json").write_text(json.dumps({**META.to_json(), "version": 1}, indent=2) + "\n")
    eps = [episode(t, seed=i) for i, t in enumerate(steps)]
    for i, e in enumerate(eps):
        np.savez_compressed(root / f"episode-{i:06d}-{steps[i]}.npz", **e)
    return eps


def test_version_1_dataset_still_loads_and_is_upgraded_by_a_writer(tmp_path: Path) -> None:
    root = tmp_path / "v1"
    eps = _write_version_1(root, [4, 6])
    store = EpisodeStore.open(root)
    assert store.meta.version == 1 and store.meta.spec == META.spec and store.verify() == 2
    for i, e in enumerate(eps):
        got = store.load(i)
        assert not got["terminated"] and got["terminated"].dtype == np.bool_
        for k in e:
            np.testing.assert_array_equal(got[k], e[k])
    from data.sampler import SequenceSampler

    batch = SequenceSampler(store, batch=4, length=3, seed=0).sample()
    assert (batch["terminal"] == 0).all() and (batch["mask"] == 1).all()
    # a writer (create_or_open with today's meta) carries on, raising meta.json to the current version
    writer = EpisodeStore.create_or_open(root, META)
    assert writer.meta == META and json.loads((root / "meta.json").read_text())["version"] == FORMAT_VERSION
    writer.append({**episode(2), "terminated": True})
    again = EpisodeStore.open(root)
    assert [bool(again.load(i)["terminated"]) for i in again.indices()] == [False, False, True]
    assert FORMAT_VERSION == 2
