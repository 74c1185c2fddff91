"""What a policy search runs on, built from a ``SearchSpec`` of plain values: the environment, the policy, Û(θ).

``build_search(spec)`` loads the model (a train-model / train-agent folder, or ``"sim"`` for MuJoCo itself),
builds the real environment, the parametric policy (its observation normalization from the model, or from
uniform-random episodes in MuJoCo) and the evaluator of θ ``[N, dim θ]``: rollouts from m start states, fresh
episodes' initial states in MuJoCo or beliefs filtered from the model's dataset at random (episode, time) pairs.
Everything follows from the spec, so a Ray shard given the same (picklable) spec builds the same evaluator on
any node (``world_model.dist.sharded``), never from a pickled model. Errors name the policy-search flags the
fields mirror (``--model``, ``--data``), as ``world_model.cli.UsageError`` / ``RunError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.cli import RunError, UsageError


@dataclass(frozen=True)
class SearchSpec:
    """The inputs of ``build_search``: paths, seeds and sizes only (picklable, so shards rebuild from it)."""

    model: str
    """``"sim"`` (MuJoCo itself) or a train-model / train-agent OUT folder."""
    task: str | None = None
    """domain-task, e.g. ``cartpole-swingup``; None: the trained model's (required with ``"sim"``)."""
    seed: int = 0
    """Seeds the start states, the learned model's rollout noise and the environment."""
    episode_steps: int | None = None
    """Env steps per episode of the real environment."""
    action_repeat: int | None = None
    """With ``"sim"``: env steps per decision (None: the task's default); a trained model fixes its own."""
    data: Path | None = None
    """With a trained model: its dataset folder (None: the one the model names, or ``MODEL/data``)."""
    horizon: int | None = None
    """T, decisions per rollout (None: an episode's decisions)."""
    policy: str = "linear"
    """The policy kind, ``linear`` or ``mlp`` (``planner.policies.make_policy``)."""
    hidden: int | None = None
    """Hidden units of the mlp policy (None: 16)."""
    rollouts: int = 4
    """m, start states per Û(θ)."""
    discount: float = 0.99
    """γ of the searched return, in (0, 1]."""
    threads: int = 1
    """MuJoCo rollout threads (the caller sets torch's)."""


@dataclass
class Search:
    """What a policy search runs on, built from its spec alone (so a shard on another node builds the same)."""

    env: Any
    policy: Any
    evaluator: Any
    starts_info: list[Any]
    data: Path | None
    repeat: int
    horizon: int


def build_search(spec: SearchSpec) -> Search:
    """The environment, the policy and Û(θ)'s evaluator for ``spec`` (the model loaded from its folder)."""
    from planner.policies import make_policy

    model, task_spec, trained = _cli.load_planning_model(spec.model)
    if task_spec is not None and task_spec.obs_kind != "proprio":
        raise UsageError(f"--model {spec.model} observes pixels; policy search needs a proprio model")
    env = _cli.planning_env(spec.task, task_spec, spec.model, seed=spec.seed, episode_steps=spec.episode_steps,
                            action_repeat=spec.action_repeat)  # fmt: skip
    data = store = None
    if task_spec is not None:
        named = trained.get("data")
        if spec.data is not None and not spec.data.is_dir():
            what = "is a file, expected a dataset folder" if spec.data.exists() else "no such dataset folder"
            raise UsageError(f"--data {spec.data}: {what}")
        data = spec.data or next((Path(d) for d in (named, Path(spec.model) / "data") if d and Path(d).is_dir()),
                                 None)  # fmt: skip
        if data is None:
            raise UsageError(f"--data: no dataset for --model {spec.model} (it names {named!r}); pass --data DIR")
        store = _open_data(Path(data), task_spec, spec.model)
    repeat = env.action_repeat
    horizon = spec.horizon or env.max_decisions
    base = spec.seed * 10_007

    if model is None:
        mean, std = observation_stats(env, base + 200_000)
    else:
        mean, std = model.obs_mean.cpu().double(), model.obs_std.cpu().double()
    policy = make_policy(spec.policy, env.obs_shape[0], env.action_low, env.action_high, mean, std,
                         hidden=spec.hidden or 16)  # fmt: skip

    starts_info: list[Any]
    if model is None and getattr(env, "gym_env", None) is not None:
        raise UsageError(f"--model sim --task {spec.task}: policy search through the true simulator needs the "
                         "observations of its rollouts, which it computes for dm-control tasks only; search through "
                         "a trained model (--model DIR)")  # fmt: skip
    if model is None:
        from world_model.agents.policy_eval import SimulatorPolicyEvaluator

        starts = []
        for i in range(spec.rollouts):
            env.reset(seed=base + 100_000 + i)
            starts.append(env.physics.copy(share_model=False))
        evaluator: Any = SimulatorPolicyEvaluator.from_env(env.dm_env, starts, policy, horizon, repeat,
                                                           discount=spec.discount, nthread=spec.threads)  # fmt: skip
        starts_info = [base + 100_000 + i for i in range(spec.rollouts)]
    else:
        from world_model.agents.policy_eval import LatentPolicyEvaluator

        beliefs, starts_info = _latent_starts(model, store, spec.rollouts, base + 300_000)
        evaluator = LatentPolicyEvaluator(model, policy, beliefs, horizon, discount=spec.discount, seed=spec.seed)
    return Search(env, policy, evaluator, starts_info, Path(data) if data is not None else None, repeat, horizon)


def observation_stats(env: Any, seed: int, episodes: int = 2) -> tuple[Any, Any]:
    """Mean and std ``[D]`` of the observations of uniform-random episodes (std floored at 0.01)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    seen = []
    for e in range(episodes):
        obs, done = env.reset(seed=seed + e), False
        seen.append(obs)
        while not done:
            obs, _, done = env.step(rng.uniform(env.action_low, env.action_high))
            seen.append(obs)
    seen = np.asarray(seen, dtype=np.float64)
    return seen.mean(0), np.maximum(seen.std(0), 1e-2)


def _open_data(data: Path, spec: Any, model_path: str) -> Any:
    """The dataset at ``data``, checked to hold what the model at ``model_path`` (its ``spec``) observes."""
    from data.store import DatasetError, EpisodeStore

    try:
        store = EpisodeStore.open(data)
    except DatasetError as e:
        raise _cli.dataset_error(e, data) from None
    m = store.meta
    if (m.task, m.obs_kind, tuple(m.obs_shape)) != (spec.task, spec.obs_kind, tuple(spec.obs_shape)):
        raise UsageError(f"--data {data} holds {m.task} {m.obs_kind} observations {list(m.obs_shape)}; --model "
                         f"{model_path} was trained on {spec.task} {spec.obs_kind} observations "
                         f"{list(spec.obs_shape)}")  # fmt: skip
    if store.num_episodes == 0:
        raise UsageError(f"--data {data} holds no episodes")
    return store


def _latent_starts(model: Any, store: Any, m: int, seed: int) -> tuple[Any, list[list[int]]]:
    """m beliefs filtered from random (episode, time) pairs of the dataset ``store``, and the pairs."""
    import numpy as np
    import torch

    from data.store import DatasetError
    from world_model.agents.policy_eval import filter_starts
    from world_model.learned.rssm import LatentState

    rng = np.random.default_rng(seed)
    indices = store.indices()
    deters, stochs, pairs = [], [], []
    for _ in range(m):
        index = int(indices[rng.integers(len(indices))])
        try:
            episode = store.load(index)
        except DatasetError as e:
            raise RunError(f"--data: {e}") from None
        obs, actions = episode[store.meta.obs_key], episode["action"]
        t = int(rng.integers(len(actions)))
        belief = filter_starts(model, torch.as_tensor(obs)[None], torch.as_tensor(actions)[None], [t])
        deters.append(belief.deter)
        stochs.append(belief.stoch)
        pairs.append([index, t])
    return LatentState(torch.cat(deters), torch.cat(stochs)), pairs
