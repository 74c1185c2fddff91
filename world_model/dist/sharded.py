"""A population ``[N, dim θ]`` evaluated over Ray actors: the planner's ``Evaluator`` protocol, sharded.

Each shard is an actor that builds its own evaluator from the policy search's ``SearchSpec`` (a model folder
or ``sim``, seeds; ``world_model.agents.search_setup.build_search``), never from a pickled model or simulator.
The rows are split into contiguous blocks, one per shard, and the returns put back in row order. The
evaluators use common random numbers (every call rolls out from the same start states with the same noise,
whatever the row), so a row's return depends on neither the generation's split nor the number of shards:
bit for bit through MuJoCo, to float rounding through a learned model (a matmul's blocking can depend on
its batch size).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from planner.protocols import Rollout, batch_dims
from world_model.agents.search_setup import SearchSpec, build_search  # imports world_model.cli: sets MUJOCO_GL

#: A shard that dies is restarted (it rebuilds its evaluator) and its batch retried, this often.
MAX_RESTARTS = 3


class PolicyShard:
    """One actor: the evaluator a policy search with this spec would build."""

    def __init__(self, spec: SearchSpec) -> None:
        torch.set_num_threads(spec.threads)
        self.evaluator = build_search(spec).evaluator

    def evaluate(self, candidates: Tensor) -> Tensor:
        with torch.no_grad():
            return self.evaluator.evaluate(candidates)

    def rollout(self, candidates: Tensor) -> tuple[Tensor, Tensor | None]:
        with torch.no_grad():
            r = self.evaluator.rollout(candidates)
        return r.returns, r.stderr


class ShardedEvaluator:
    """``evaluate`` / ``rollout`` of ``[N, *shape]`` split over ``shards`` actors built from ``spec``.

    ``local`` is the driver's own evaluator for the same spec: it gives the shape, and the shards must agree
    with it. ``on_close`` runs after the actors are gone (e.g. stopping the Ray instance the caller started).
    """

    def __init__(self, ray: Any, spec: SearchSpec, shards: int, local: Any,
                 on_close: Callable[[], None] | None = None) -> None:  # fmt: skip
        if shards < 1:
            raise ValueError(f"shards must be >= 1, got {shards}")
        self.ray, self.local, self.on_close = ray, local, on_close
        self.shape = tuple(local.shape)
        actor = ray.remote(num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(PolicyShard)
        self.actors = [actor.remote(spec) for _ in range(shards)]

    def _split(self, candidates: Tensor) -> list[Tensor]:
        lead = batch_dims(candidates, self.shape, "ShardedEvaluator")
        if len(lead) != 1:
            raise ValueError(f"ShardedEvaluator: candidates must be [N, *{list(self.shape)}], "
                             f"got {list(candidates.shape)}")  # fmt: skip
        blocks = torch.tensor_split(candidates.detach().cpu(), min(len(self.actors), candidates.shape[0]))
        return [b for b in blocks if b.shape[0] > 0]

    def evaluate(self, candidates: Tensor) -> Tensor:
        blocks = self._split(candidates)
        refs = [a.evaluate.remote(b) for a, b in zip(self.actors, blocks, strict=False)]
        return torch.cat(self.ray.get(refs)).to(candidates.device)

    def rollout(self, candidates: Tensor) -> Rollout:
        blocks = self._split(candidates)
        parts = self.ray.get([a.rollout.remote(b) for a, b in zip(self.actors, blocks, strict=False)])
        returns = torch.cat([r for r, _ in parts]).to(candidates.device)
        stderr = None if any(s is None for _, s in parts) else torch.cat([s for _, s in parts]).to(candidates.device)
        return Rollout(returns=returns, stderr=stderr)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []
        if hasattr(self.local, "close"):
            self.local.close()
        if self.on_close is not None:
            self.on_close()
