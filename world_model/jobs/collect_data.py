"""Collect uniform-random episodes of a dm-control task into a dataset folder (see data/store.py).

    python scripts/collect_data.py --task cartpole-swingup --episodes 5 --out data/cartpole

Each episode is written as it finishes, so a killed run keeps every finished episode, and a rerun
on the same folder appends. Episode k of the dataset (its index) is seeded from (--seed, k), so
collecting 5 and then 5 more gives the same 10 episodes as collecting 10 at once.

``--workers N`` collects on N Ray actors (``world_model.dist.collection``), each building its environment
once; the driver hands out the indices, so the files are the same as with one worker, byte for byte.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.cli import ArgumentParser, RunError, UsageError, nonnegative_int, positive_int


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="domain-task, e.g. cartpole-swingup, cup-catch, finger-turn_easy")
    p.add_argument("--episodes", required=True, type=positive_int, help="episodes to add")
    p.add_argument("--out", required=True, type=Path, help="dataset folder (created, or appended to)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="base seed (default 0)")
    p.add_argument("--action-repeat", type=positive_int, default=None, help="env steps per action (default: PlaNet's)")
    p.add_argument(
        "--episode-steps", type=positive_int, default=None,
        help="env steps per episode, a multiple of the repeat (default: 1000, or a gym id's max_episode_steps)"
    )
    p.add_argument("--pixels", action="store_true", help="record 64x64 RGB frames instead of proprio vectors")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="1: collect here (default); N > 1: on N Ray actors of a local instance")
    p.add_argument("--address", default=None, help="collect on the Ray cluster at HOST:PORT (or auto) instead")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _cli.check_out(args.out)

    from data.envs import RenderError, default_action_repeat, make_env

    with _cli.env_errors():
        repeat = args.action_repeat or default_action_repeat(args.task)
    if args.episode_steps is not None and args.episode_steps % repeat:
        lo = args.episode_steps // repeat * repeat
        hint = f"e.g. {lo} or {lo + repeat}" if lo else f"e.g. {repeat}"
        raise UsageError(
            f"--episode-steps {args.episode_steps} must be a multiple of the action repeat {repeat} ({hint})"
        )
    try:
        env = make_env(
            args.task, seed=args.seed, action_repeat=repeat, pixels=args.pixels, episode_steps=args.episode_steps
        )
    except RenderError as e:
        raise RunError(f"--pixels: {e}") from None

    import numpy as np
    from tqdm import tqdm

    from data.collect import episode_seeds, random_policy, run_episode
    from data.store import DatasetError, DatasetMeta, EpisodeStore, MetaMismatchError

    _cli.prepare_out(args.out)  # creates it, or says (exit 2) why it can't be written
    try:
        store = EpisodeStore.create_or_open(args.out, DatasetMeta.from_env(env))
        entries = store.entries()
    except MetaMismatchError as e:
        raise UsageError(str(e)) from None
    except DatasetError as e:
        raise _cli.dataset_error(e, args.out, "--out") from None
    # The smallest indices not yet taken: after a sequential run these follow the last one; after a killed
    # parallel run (whose episodes finish out of order) they fill its gaps first.
    taken, indices, k = {e.index for e in entries}, [], 0
    while len(indices) < args.episodes:
        if k not in taken:
            indices.append(k)
        k += 1

    returns: list[float] = []
    env_steps = 0
    with tqdm(total=args.episodes, unit="ep", desc=env.task, dynamic_ncols=True) as bar:

        def done(index: int, ret: float, decisions: int) -> None:
            nonlocal env_steps
            returns.append(ret)
            env_steps += decisions * repeat
            bar.update(1)
            bar.set_postfix(env_steps=env_steps, mean_return=f"{np.mean(returns):.1f}")

        if args.workers > 1 or args.address:
            from world_model.dist import cluster
            from world_model.dist.collection import CollectSpec, collect

            spec = CollectSpec(args.task, args.seed, repeat, args.pixels, env.episode_steps, str(args.out))
            ray = cluster.start(args.workers if not args.address else None, args.address)
            try:
                collect(ray, spec, indices, args.workers, lambda r: done(r["index"], r["return"], r["decisions"]))
            except Exception as e:  # a worker's error arrives wrapped by Ray: its last line
                raise RunError(f"collection failed: {_cli.one_line(str(e).strip().splitlines()[-1])}") from None
            finally:
                cluster.stop()
        else:
            for index in indices:
                init_seed, policy_seed = episode_seeds(args.seed, index)
                try:
                    episode = run_episode(env, random_policy(env, policy_seed), seed=init_seed)
                    store.publish(episode, index)
                except RenderError as e:
                    raise RunError(str(e)) from None
                except (DatasetError, OSError) as e:
                    raise RunError(f"cannot write episode to {args.out}: {e}") from None
                done(index, float(episode["reward"].sum()), len(episode["reward"]) - 1)

    print(
        f"collected {len(returns)} episodes ({env_steps} env steps) of {env.task} to {args.out}: "
        f"mean return {np.mean(returns):.1f} ± {np.std(returns):.1f}; dataset now holds {store.num_episodes} episodes"
    )
    return 0

