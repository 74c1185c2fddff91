"""Episodes in the real environment: an agent acts decision by decision, and each decision is recorded.

``play_episodes(agent, controller, env, config)`` is run-mpc's loop: episode ``e`` starts from the environment's
reset with ``episode_seed(seed, e)``, the agent picks every action (planning, or a fixed policy), and per episode
it counts the return and the fallbacks (decisions where no candidate had a finite return). A ``Recorder`` gets
each decision's plan, imagined rollouts and executed step; the first episode can be filmed as an animated GIF.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from world_model.recording import Recorder


@dataclass(frozen=True)
class EpisodeConfig:
    """Which episodes to play, and whether to film the first."""

    episodes: int
    """How many episodes (M)."""
    seed: int = 0
    """Episode ``e`` starts from the environment's reset with ``episode_seed(seed, e)``."""
    video: Path | None = None
    """Write the first episode here as an animated GIF (one frame per decision, real time); None: no video."""
    video_size: int = 128
    """The video's frame size in pixels."""


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of a run seeded ``seed`` (policy-search's real episodes use it too)."""
    return seed * 10_007 + episode


@dataclass
class EpisodeProgress:
    """The episodes so far, updated in place after every decision (what the callbacks read)."""

    returns: list[float] = field(default_factory=list)
    """The finished episodes' returns."""
    fallbacks: list[int] = field(default_factory=list)
    """Per finished episode, its decisions where no candidate had a finite return."""
    plan_ms: list[float] = field(default_factory=list)
    """Every decision's planning time (ms)."""
    decisions: int = 0
    """Decisions taken, over all episodes."""
    env_steps: int = 0
    """Environment steps taken (decisions times the action repeat)."""
    episode: int = 0
    """The episode being played (the last one, once all are done)."""
    episode_return: float = 0.0
    """Its return so far."""
    episode_fallbacks: int = 0
    """Its fallbacks so far."""
    video: dict[str, Any] | None = None
    """Once the first episode is filmed: ``{"path", **write_gif's info}``."""

    @property
    def ms_per_decision(self) -> float:
        """Mean planning time per decision (ms)."""
        return float(np.mean(self.plan_ms))


def play_episodes(
    agent: Any,
    controller: Any,
    env: Any,
    config: EpisodeConfig,
    *,
    recorder: Recorder | None = None,
    elites: int | None = None,
    on_decision: Callable[[EpisodeProgress], None] | None = None,
    on_episode: Callable[[EpisodeProgress], None] | None = None,
) -> EpisodeProgress:
    """Play ``config.episodes`` episodes of ``agent`` (``agent(obs, callback) -> action``, ``reset()``,
    ``evaluator``: its model's evaluator, None for a fixed policy) in ``env`` and return what they gave.

    ``controller`` holds each decision's ``last_plan`` (the agent's MPC, or a ``PolicyController`` itself);
    ``recorder`` (default: none) gets every decision, its optimizer's ``elites`` marked; ``on_decision`` runs after
    every decision and ``on_episode`` after every episode (say, to write the results so far).
    """
    rec = recorder if recorder is not None else Recorder()
    p = EpisodeProgress()
    for episode in range(config.episodes):
        agent.reset()
        obs = env.reset(seed=episode_seed(config.seed, episode))
        p.episode, p.episode_return, p.episode_fallbacks, done = episode, 0.0, 0, False
        frames = [env.render(config.video_size)] if config.video is not None and episode == 0 else None
        while not done:
            decision, env_step = p.decisions, p.env_steps
            action = agent(obs, callback=rec.plan_callback(decision, env_step, elites=elites))
            plan = controller.last_plan
            p.plan_ms.append(plan.time_ms)
            evaluator = agent.evaluator
            if evaluator is not None:
                if rec.heavy(decision):
                    rec.log_imagined(decision, env_step, evaluator.rollout, plan=plan.solution)
                if rec.enabled:
                    rec.log_executed_prediction(decision, env_step, evaluator.rollout, plan.solution)
            if plan.fallback is not None and bool(plan.fallback.any()):
                p.episode_fallbacks += 1
                rec.log_fallback(decision, env_step)
            obs, reward, done = env.step(action)
            p.episode_return += reward
            if frames is not None:
                frames.append(env.render(config.video_size))
            rec.log_env(decision, env_step, action=action, reward=reward, episode_return=p.episode_return,
                        frame=lambda: env.render(64))  # fmt: skip
            p.decisions += 1
            p.env_steps += env.action_repeat
            if on_decision is not None:
                on_decision(p)
        if frames is not None and config.video is not None:
            p.video = _write_video(config.video, frames, env)
        rec.log_eval(p.env_steps, p.episode_return, name="episode_return")
        p.returns.append(p.episode_return)
        p.fallbacks.append(p.episode_fallbacks)
        if on_episode is not None:
            on_episode(p)
    return p


def _write_video(path: Path, frames: list[Any], env: Any) -> dict[str, Any]:
    """``frames`` as an animated GIF at ``path``, in real time (one frame per decision)."""
    from world_model.video import write_gif

    fps = 1.0 / (env.control_timestep() * env.action_repeat)
    path.parent.mkdir(parents=True, exist_ok=True)
    return {"path": str(path), **write_gif(path, frames, fps)}
