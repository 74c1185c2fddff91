"""Random-policy episodes collected on Ray actors, each with its environment built once.

The driver hands out episode indices; an episode's seeds follow from ``(seed, index)`` alone
(``data.collect.episode_seeds``), and a worker publishes it under its index (``EpisodeStore.publish``:
temp file, fsync, a link that fails if the name exists). So the dataset does not depend on how many
workers there were or which ran what, and an episode retried after its worker died is never written twice.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

#: A collector that dies (SIGKILL, a lost node) is restarted, and its unfinished episode retried, this often.
MAX_RESTARTS = 3


@dataclass(frozen=True)
class CollectSpec:
    """What a collector needs to build its environment and open the dataset (plain data, never objects)."""

    task: str
    seed: int
    action_repeat: int
    pixels: bool
    episode_steps: int
    root: str


class EpisodeCollector:
    """One worker: an environment and the dataset, then episodes by index."""

    def __init__(self, spec: CollectSpec) -> None:
        import world_model.cli  # noqa: F401  (first: sets MUJOCO_GL before mujoco is imported)
        from data.envs import make_env
        from data.store import EpisodeStore

        self.spec = spec
        self.env = make_env(spec.task, seed=spec.seed, action_repeat=spec.action_repeat, pixels=spec.pixels,
                            episode_steps=spec.episode_steps)  # fmt: skip
        self.store = EpisodeStore.open(spec.root)

    def collect(self, index: int) -> dict[str, Any]:
        """Play and publish episode ``index``; its return and length."""
        from data.collect import episode_seeds, random_policy, run_episode

        init_seed, policy_seed = episode_seeds(self.spec.seed, index)
        episode = run_episode(self.env, random_policy(self.env, policy_seed), seed=init_seed)
        path = self.store.publish(episode, index)
        return {"index": index, "return": float(episode["reward"].sum()), "decisions": len(episode["reward"]) - 1,
                "path": str(path)}  # fmt: skip


def collect(ray: Any, spec: CollectSpec, indices: Sequence[int], workers: int,
            on_episode: Callable[[dict[str, Any]], None]) -> None:  # fmt: skip
    """Episodes ``indices`` on ``workers`` actors (two in flight each, so none waits for the driver)."""
    actor = ray.remote(num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(EpisodeCollector)
    actors = [actor.remote(spec) for _ in range(max(1, min(workers, len(indices))))]
    queue = list(indices)
    pending: dict[Any, Any] = {}

    def submit(a: Any) -> None:
        if queue:
            pending[a.collect.remote(queue.pop(0))] = a

    for a in actors:
        submit(a)
        submit(a)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                a = pending.pop(ref)
                on_episode(ray.get(ref))
                submit(a)
    finally:
        for a in actors:
            ray.kill(a)
