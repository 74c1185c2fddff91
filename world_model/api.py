"""The Python API: what a user does from a notebook or a script of their own, each in one call.

    from world_model import api

    env = api.make_env("cartpole-swingup", seed=0)
    agent = api.load_agent("benchmarks/six-tasks/models/cartpole-swingup", env)  # plans as its loop planned
    action = agent(env.reset(seed=0))                                             # numpy in, numpy out
    returns = api.play(env, api.load_agent(MODEL, env, optimizer="cmaes"), episodes=1)
    store = api.collect(env, "runs/data", episodes=5)                             # random episodes
    fitted = api.train_model("runs/data", "runs/model", steps=200, preset="tiny")
    loop = api.online_loop("cartpole-swingup", "runs/agent", env_steps=20_000)   # loop.run(), or loop.episode()

Every optimizer of ``planner.OPTIMIZERS`` plans through a model (``optimizer=``), with the preset's budget for
it unless given (``population=``, ``iterations=``, ...); a model plans with the budget its own loop used when the
optimizer is the loop's. ``planner.make_optimizer`` and ``planner.optimize`` search any ``Evaluator`` directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from data.collect import episode_seeds, random_policy, run_episode
from data.envs import make_env
from data.store import DatasetMeta, EpisodeStore
from planner import OPTIMIZERS, make_optimizer, optimize
from planner.mpc import MPC
from world_model.agents.agent import LatentAgent
from world_model.agents.episodes import EpisodeConfig, play_episodes
from world_model.learned.checkpoint import load_run, read_checkpoint
from world_model.learned.fit import FitConfig, FitState, fit
from world_model.learned.training import TrainResult
from world_model.learned.training_run import resume_run
from world_model.online import LoopConfig, LoopState, OnlineLoop, PlanConfig, read_curve
from world_model.presets import PRESETS, loop_preset

__all__ = ["OPTIMIZERS", "collect", "load_agent", "make_env", "make_optimizer", "online_loop", "optimize", "play",
           "read_curve", "train_model"]  # fmt: skip


def collect(env: Any, data: str | Path, episodes: int, seed: int = 0) -> EpisodeStore:
    """Uniform-random episodes of ``env`` appended to the episode store ``data`` (created if new), episode i
    seeded by (seed, i) as collect-data seeds it, so the same call gives the same files."""
    store = EpisodeStore.create_or_open(data, DatasetMeta.from_env(env))
    for _ in range(episodes):
        i = store.num_episodes
        init_seed, policy_seed = episode_seeds(seed, i)
        store.append(run_episode(env, random_policy(env, policy_seed), seed=init_seed))
    return store


def load_agent(model: str | Path, env: Any, *, optimizer: str | None = None, horizon: int | None = None,
               seed: int = 0, noise: float = 0.0, device: str = "cpu", bf16: bool | None = None,
               **budget: int) -> LatentAgent:  # fmt: skip
    """A trained model (a run folder or a shipped weights-only one) as an agent for ``env``: ``agent(obs) ->
    action``, planning every decision through the model as run-mpc would with the same flags
    (``PlanConfig.of_model``: the loop's own optimizer and budget by default; ``bf16``: imagine with the matmuls
    in bfloat16, None as the model's loop did); ``agent.reset()`` between episodes.

    Raises:
        world_model.learned.checkpoint.CheckpointError: no model there, or one for another task.
        ValueError: an unknown optimizer, or a budget option it does not take.
    """
    rssm, _, extra = load_run(model, env.task, tuple(env.obs_shape), device)
    plan, _ = PlanConfig.of_model(extra, None, optimizer, horizon, **budget)
    opt = make_optimizer(plan.optimizer, shape=(plan.horizon, *env.action_shape), low=env.action_low,
                         high=env.action_high, seed=seed, device=device, **plan.options)  # fmt: skip
    return LatentAgent(rssm, MPC(opt, warm_start=plan.warm_start, noise_std=noise, seed=seed), seed=seed,
                       bf16=plan.bf16 if bf16 is None else bf16)  # fmt: skip


def play(env: Any, agent: Any, episodes: int = 1, seed: int = 0) -> list[float]:
    """The returns of ``episodes`` episodes of ``agent`` (``load_agent``'s) in ``env``: run-mpc's episode loop
    (``agents.episodes.play_episodes``), so the same model, flags and seed give run-mpc's returns."""
    return play_episodes(agent, agent.mpc, env, EpisodeConfig(episodes, seed)).returns


def train_model(data: str | Path, out: str | Path, steps: int, *, preset: str = "cpu", seed: int = 0,
                device: str = "cpu", **schedule: Any) -> TrainResult:  # fmt: skip
    """Train a new RSSM of ``preset`` on the episode store ``data`` for ``steps`` updates into ``out`` (its
    ``latest.pt`` is what ``load_agent`` and ``run_mpc.py --model`` load). ``schedule``: ``FitConfig``'s
    ``eval_every``, ``checkpoint_every``, ``val_fraction``, ``val_batches``.

    Raises:
        FileExistsError: ``out`` holds a run already (train-model's ``--resume`` continues one).
    """
    out = Path(out)
    if (out / "latest.pt").exists():
        raise FileExistsError(f"{out} holds a run already; give a new folder")
    out.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore.open(data)
    config = FitConfig(steps, seed=seed, **schedule)
    state = FitState.new(store, PRESETS[preset].model, PRESETS[preset].train, config, device)
    return fit(store, out, state, config, preset=preset, device=device)


def online_loop(task: str, out: str | Path, env_steps: int, *, preset: str | None = None, seed: int = 0,
                optimizer: str = "cem", horizon: int | None = None, device: str = "cpu",
                episode_steps: int | None = None, plan_bf16: bool = False, log: Callable[[str], None] = print,
                **schedule: Any) -> OnlineLoop:  # fmt: skip
    """The online loop on ``task`` in the run folder ``out`` (its episodes in ``out/data``), ready to ``run()`` or
    to step with ``start()`` and ``episode()``. ``preset`` defaults to ``DEFAULT_PRESET`` (``cpu-value``). A folder
    holding a run continues it (its planner and training settings are the run's, and so is the preset unless
    ``preset`` names one). ``schedule``: ``LoopConfig``'s ``seed_episodes``, ``updates_per_episode``,
    ``eval_every``, ``noise``; ``plan_bf16``: imagine with the matmuls in bfloat16 (AVX512_BF16; a continued run
    keeps its own); ``log`` takes the loop's one-line messages (evaluations)."""
    out = Path(out)
    env = make_env(task, seed=seed, episode_steps=episode_steps)
    out.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore.create_or_open(out / "data", DatasetMeta.from_env(env))
    run, payload = None, None
    if (out / "latest.pt").exists():
        payload = read_checkpoint(out / "latest.pt")
    preset = loop_preset(preset, None if payload is None else payload["extra"].get("preset"))
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r}: expected one of {', '.join(PRESETS)}")
    plan = replace(PlanConfig.from_preset(PRESETS[preset].planner, optimizer, horizon), bf16=plan_bf16)
    if payload is not None:
        run = resume_run(payload, out / "latest.pt", torch.device(device))
        plan = PlanConfig.of_run(payload["extra"], PRESETS[preset].planner, optimizer)
    return OnlineLoop(env, store, out, model_config=PRESETS[preset].model, train_config=PRESETS[preset].train,
                      plan=plan, loop=LoopConfig(env_steps, seed=seed, **schedule), preset=preset, device=device,
                      state=LoopState.of(out, run), log=log)  # fmt: skip
