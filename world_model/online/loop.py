"""The online PlaNet loop as an object: seed episodes, then {C model updates; one planned episode} until N env steps.

    loop = OnlineLoop(env, store, out, model_config=..., train_config=..., plan=PlanConfig(...),
                      loop=LoopConfig(env_steps=20_000), preset="cpu")
    loop.run()                       # or: loop.start(); while not loop.done: row = loop.episode()

Training episodes are planned with N(0, noise²) action noise and appended to the store; an evaluation episode
without noise follows every E env steps and the last one. ``out/curve.csv`` and ``curve.png`` follow every
episode, ``out/latest.pt`` every C updates.

What is on disk decides where a run stands: the episodes in the store (env steps, episodes) and the
checkpoint's update count (``LoopState``). Train episode j follows (j + 1)·C updates (``due``: fewer where episodes
end early), so resuming after a kill
anywhere redoes at most the unfinished episode or the updates since the last checkpoint, and a resumed run
continues bit for bit: every episode, planner and batch is seeded by (seed, its index).
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data import atomic
from data.collect import episode_seeds, random_policy, run_episode
from data.sampler import SequenceSampler
from data.store import EpisodeStore
from planner import make_optimizer
from planner.mpc import MPC
from world_model.agents.agent import LatentAgent
from world_model.learned.checkpoint import capture_rng, save_checkpoint
from world_model.learned.rssm import RSSMConfig
from world_model.learned.training import BlockSeededBatches, TrainConfig, evaluate, train
from world_model.learned.training_run import TrainingRun, new_run
from world_model.online.config import LoopConfig, PlanConfig
from world_model.online.curve import CURVE, read_curve, write_curve
from world_model.recording import Recorder

CHECKPOINT = "latest.pt"
PROFILE = "profile.json"
"""Seconds per phase of the loop, summed over the run's processes (written after every episode)."""
PHASES = ("seed_env", "seed_policy", "train_env", "train_planning", "updates", "held_out_check", "eval_env",
          "eval_planning", "writing")  # fmt: skip
EVAL_INDEX = 1_000_000
"""Evaluation episode k of dataset position pos has index EVAL_INDEX + pos: seeds of its own."""


@dataclass
class LoopState:
    """Where a run stands when the loop is built: what its folder holds."""

    run: TrainingRun | None = None
    """The model, Adam, the batch generator and the update count (``training_run.resume_run`` of the checkpoint);
    None for a new run: the model is then built after the seed episodes."""
    rows: list[dict[str, Any]] = field(default_factory=list)
    """The curve so far (``curve.csv``'s rows); rows of episodes a kill lost are dropped when the loop starts."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Seconds per phase (``PHASES``) so far, earlier processes included (``profile.json``)."""
    profiled_s: float = 0.0
    """The wall seconds those phases fall in: each process's, from the loop's construction to its last write."""

    @classmethod
    def of(cls, out: Path, run: TrainingRun | None) -> LoopState:
        """The state of the run folder ``out`` with its checkpoint's ``run`` (None if it has none)."""
        path = Path(out) / PROFILE
        profile = json.loads(path.read_text()) if path.exists() else {}
        seconds = {k: float(v) for k, v in profile.get("seconds", {}).items()}
        return cls(run, [dict(r) for r in read_curve(Path(out) / CURVE)], seconds, float(profile.get("wall_s", 0.0)))


@dataclass(frozen=True)
class LoopResult:
    """Where ``run()`` ended."""

    env_steps: int
    episodes: int
    updates: int
    last_eval: tuple[int, float] | None
    """(env steps, return) of the last evaluation episode, if any."""
    wall_s: float
    """Wall seconds of the run, earlier processes included."""


class OnlineLoop:
    """The online loop over one environment, its episode store and its run folder.

    Args:
        env: a ``data.envs`` environment (``make_env``): reset/step, action bounds, ``action_repeat``.
        store: the episode store the loop appends to (``out/data`` for the train-agent job).
        out: the run folder: ``curve.csv``, ``curve.png``, ``latest.pt``.
        model_config, train_config: the RSSM's sizes and heads, and how it trains (a resumed run keeps its own).
        plan: the planner of every decision (kept with the checkpoint).
        loop: the schedule.
        preset: the name the configs came from, kept with the checkpoint (a model plans by its loop's preset).
        device: where the model trains and plans.
        recorder: a ``world_model.recording`` recorder (default: records nothing).
        state: the resume state (default: a new run).
        should_stop: polled before each update and each decision; when it turns true the loop saves what it has
            and raises KeyboardInterrupt (SIGINT's ``cli.StopFlag``).
        progress: called with the loop after the seed episodes and after every curve row (a progress bar).
        log: where the loop's one-line messages go (evaluations).
    """

    def __init__(self, env: Any, store: EpisodeStore, out: Path, *, model_config: RSSMConfig,
                 train_config: TrainConfig, plan: PlanConfig, loop: LoopConfig, preset: str,
                 device: torch.device | str = "cpu", recorder: Recorder | None = None, state: LoopState | None = None,
                 should_stop: Callable[[], bool] = lambda: False,
                 progress: Callable[[OnlineLoop], None] = lambda loop: None,
                 log: Callable[[str], None] = print) -> None:  # fmt: skip
        self.env, self.store, self.out = env, store, Path(out)
        self.model_config, self.train_config, self.plan, self.config = model_config, train_config, plan, loop
        self.preset, self.device = preset, torch.device(device)
        self.rec = recorder if recorder is not None else Recorder()
        self.state = state if state is not None else LoopState()
        self.should_stop, self.progress, self.log = should_stop, progress, log
        self.rows = self.state.rows
        self.seconds: defaultdict[str, float] = defaultdict(float, self.state.seconds)
        """Seconds per phase (``PHASES``): where the run's time goes (a kill loses those since the last episode)."""
        self.wall_before = float(self.rows[-1]["wall_s"]) if self.rows else 0.0
        self._wall0 = time.perf_counter()
        self.model: Any = None  # built by start(), after the seed episodes
        self.step = 0
        """Model updates done."""
        self.last: dict[str, float] = {}
        """The latest loss and held-out reward error (curve columns)."""

    # ------------------------------------------------------------------------------------------------ state

    @property
    def checkpoint(self) -> Path:
        return self.out / CHECKPOINT

    @property
    def env_steps(self) -> int:
        return self.store.num_env_steps

    @property
    def done(self) -> bool:
        """The store holds the env steps the loop was asked for."""
        return self.store.num_env_steps >= self.config.env_steps

    def wall(self) -> float:
        """Wall seconds of the run so far, earlier processes included."""
        return round(self.wall_before + time.perf_counter() - self._wall0, 1)

    @contextmanager
    def _timed(self, phase: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - t

    # ------------------------------------------------------------------------------------------------ steps

    def start(self) -> None:
        """The seed episodes still missing, then the model (new, or the resumed run's), and the curve rows of
        episodes that lack one (only the newest can: the checkpoint still holds the model that played it).
        Idempotent."""
        if self.model is not None:
            return
        env, store, cfg = self.env, self.store, self.config
        S = cfg.seed_episodes
        while store.num_episodes < S:
            i = store.num_episodes
            episode = self._play(random_policy(env, episode_seeds(cfg.seed, i)[1]), i, phase="seed")
            with self._timed("writing"):
                store.append(episode)
        self.progress(self)
        spec = store.meta.spec
        run = self.state.run
        if run is None:
            observations = [store.load(i)["obs"] for i in store.indices()[:S]] if spec.obs_kind == "proprio" else []
            run = new_run(self.model_config, self.train_config, spec, cfg.seed, self.device, observations)
        self.model, self.model_config, self.train_config = run.model, run.model_config, run.config
        self.adam, self.generator = run.optimizer, run.generator
        self.step, self.last = run.step, dict(run.extra.get("last", {}))
        self.reward_const = float(np.mean([store.load(i)["reward"][1:].mean() for i in store.indices()[:S]]))
        self.sampler = SequenceSampler(store, self.train_config.batch, self.train_config.length, seed=cfg.seed)
        self.rows[:] = [r for r in self.rows if int(r["episodes"]) <= store.num_episodes]
        for pos in range(len(self.rows), store.num_episodes):
            self._record(pos, store.load(store.entries()[pos].index))

    def episode(self) -> dict[str, Any]:
        """The next training episode: the C model updates due before it (first a held-out check of the newest
        episode, before it is trained on), then the episode planned with noise, appended to the store.
        Returns its curve row (with ``eval_return`` when an evaluation was due)."""
        self.start()
        j = self.store.num_episodes - self.config.seed_episodes
        if self.step < self.due(j):
            self._update(j)
        self.model.eval()
        index = self.store.num_episodes
        agent = LatentAgent(self.model, self._planner(index, self.config.noise), seed=index, bf16=self.plan.bf16)
        episode = self._play(agent, index, record=True, phase="train")
        with self._timed("writing"):
            self.store.append(episode)
        return self._record(index, episode)

    def run(self) -> LoopResult:
        """Episodes until the store holds ``loop.env_steps``."""
        self.start()
        while not self.done:
            self.episode()
        evals = [(int(r["env_steps"]), float(r["eval_return"])) for r in self.rows
                 if r.get("eval_return") not in (None, "")]  # fmt: skip
        return LoopResult(self.store.num_env_steps, self.store.num_episodes, self.step,
                          evals[-1] if evals else None, self.wall())  # fmt: skip

    # ------------------------------------------------------------------------------------------------ parts

    def due(self, j: int) -> int:
        """Model updates due before train episode j: C, then C more per full episode's env steps collected since
        the seed episodes ((j + 1)·C where every episode runs its full length, as dm-control's do; an episode that
        ends early, as Gymnasium's Hopper does when it falls, brings its share of C)."""
        C, S = self.config.updates_per_episode, self.config.seed_episodes
        steps = sum(e.steps for e in self.store.entries()[S : S + j]) * self.env.action_repeat
        return C + C * steps // self.env.episode_steps

    def _update(self, j: int) -> None:
        """Train to ``due(j)`` updates and save; raises KeyboardInterrupt (after saving) when told to stop."""
        cfg, C = self.config, self.config.updates_per_episode
        if j > 0 and self.step == self.due(j - 1):  # the newest episode is not trained on yet: a held-out check
            with self._timed("held_out_check"):
                newest = self.store.indices()[-1]
                held = SequenceSampler(self.store, self.train_config.batch, self.train_config.length,
                                       seed=cfg.seed + j, episodes=[newest])  # fmt: skip
                self.last.update({k: v for k, v in evaluate(self.model, [held.sample()], self.reward_const,
                                                            self.train_config).items()
                                  if k == "val_reward_mse_openloop"})  # fmt: skip
        self.model.train()
        with self._timed("updates"):
            batches = BlockSeededBatches(self.sampler, cfg.seed, C, start=self.step)
            result = train(self.model, self.adam, batches, self.train_config, steps=self.due(j),
                           start_step=self.step, generator=self.generator, should_stop=self.should_stop)  # fmt: skip
        self.step = result.step
        self.last.update(loss=float(result.last.get("loss", float("nan"))))
        self.rec.log_train(self.step, {k: v for k, v in self.last.items() if isinstance(v, float)},
                           env_step=self.store.num_env_steps)  # fmt: skip
        with self._timed("writing"):
            self.save()
        if result.stopped:
            raise KeyboardInterrupt

    def save(self) -> None:
        """``out/latest.pt``: the model, Adam, the batch generator, and what resuming needs to plan as before."""
        plan = self.plan  # plan_bf16 only when on: a float32 run's checkpoint stays as it was (test_loop_unchanged)
        save_checkpoint(self.checkpoint, self.model, self.model_config, self.store.meta.spec, step=self.step,
                        train_config=self.train_config, optimizer=self.adam,
                        rng=capture_rng({"train": self.generator}),
                        extra={"preset": self.preset, "optimizer": plan.optimizer, "horizon": plan.horizon,
                               "plan_options": plan.options, "seed": self.config.seed, "last": self.last,
                               **({"plan_bf16": True} if plan.bf16 else {})})  # fmt: skip

    def _planner(self, index: int, noise: float) -> MPC:
        """Episode ``index``'s controller, seeded by (seed, index) so a resumed run replays it."""
        s, env, plan = episode_seeds(self.config.seed, index)[1], self.env, self.plan
        opt = make_optimizer(plan.optimizer, shape=(plan.horizon, *env.action_shape), low=env.action_low,
                             high=env.action_high, seed=s, device=self.device, **plan.options)  # fmt: skip
        return MPC(opt, warm_start=plan.warm_start, noise_std=noise, seed=s + 1)

    def _play(self, policy: Any, index: int, record: bool = False, phase: str = "train") -> dict[str, np.ndarray]:
        """One episode; with ``record`` its planning is logged on the run's decision/env_step timelines. Its time
        goes to ``{phase}_planning`` (``_policy`` for the random seed episodes), the policy's calls, and
        ``{phase}_env``, the rest (the environment's steps)."""
        start, acting = time.perf_counter(), [0.0]
        try:
            return self._episode(policy, index, record, acting)
        finally:
            self.seconds[f"{phase}_planning" if phase != "seed" else "seed_policy"] += acting[0]
            self.seconds[f"{phase}_env"] += time.perf_counter() - start - acting[0]

    def _episode(self, policy: Any, index: int, record: bool, acting: list[float]) -> dict[str, np.ndarray]:
        env, rec, repeat = self.env, self.rec, self.env.action_repeat
        first = self.store.num_steps  # decisions of the dataset so far: the timelines never restart
        t = [0]

        def act(obs: np.ndarray) -> np.ndarray:
            t0 = time.perf_counter()
            try:
                return decide(obs)
            finally:
                acting[0] += time.perf_counter() - t0

        def decide(obs: np.ndarray) -> np.ndarray:
            if self.should_stop():
                raise KeyboardInterrupt  # abandon the unfinished episode; everything before it is saved
            if not record or not rec.enabled:
                return policy(obs)
            decision = first + t[0]
            t[0] += 1
            action = policy(obs, callback=rec.plan_callback(decision, decision * repeat))
            if policy.evaluator is not None:
                plan = policy.mpc.last_plan
                if rec.heavy(decision):
                    rec.log_imagined(decision, decision * repeat, policy.evaluator.rollout, plan=plan.solution)
                rec.log_executed_prediction(decision, decision * repeat, policy.evaluator.rollout, plan.solution)
                if plan.fallback is not None and bool(plan.fallback.any()):
                    rec.log_fallback(decision, decision * repeat)
            rec.log_env(decision, decision * repeat, action=action, frame=lambda: env.render(64))
            return action

        return run_episode(env, act, seed=episode_seeds(self.config.seed, index)[0])

    def _record(self, pos: int, episode: dict[str, np.ndarray]) -> dict[str, Any]:
        """Add the curve row of the episode at dataset position ``pos`` (with its evaluation, if due)."""
        cfg, repeat = self.config, self.env.action_repeat
        entries = self.store.entries()
        env_steps = sum(e.steps for e in entries[: pos + 1]) * repeat
        row: dict[str, Any] = {"env_steps": env_steps, "episodes": pos + 1,
                               "train_return": round(float(episode["reward"].sum()), 2)}  # fmt: skip
        if pos >= cfg.seed_episodes:  # a planned episode: the model as trained before it
            row["loss"] = round(self.last.get("loss", float("nan")), 4)
            if "val_reward_mse_openloop" in self.last:
                row["val_reward_mse_openloop"] = round(self.last["val_reward_mse_openloop"], 5)
            before = env_steps - entries[pos].steps * repeat
            if env_steps // cfg.eval_every > before // cfg.eval_every or env_steps >= cfg.env_steps:
                self.model.eval()
                eval_index = EVAL_INDEX + pos
                agent = LatentAgent(self.model, self._planner(eval_index, 0.0), seed=eval_index, bf16=self.plan.bf16)
                row["eval_return"] = round(float(self._play(agent, eval_index, phase="eval")["reward"].sum()), 2)
                self.rec.log_eval(env_steps, row["eval_return"])
                self.log(f"env step {env_steps}: eval return {row['eval_return']:.1f}")
        row["wall_s"] = self.wall()
        self.rec.log_eval(env_steps, row["train_return"], name="train_return")
        self.rows.append(row)
        with self._timed("writing"):
            write_curve(self.out, self.rows)
        # Its own clock, not the row's: the phases of every process fall within it, the last write included.
        wall = self.state.profiled_s + time.perf_counter() - self._wall0
        atomic.write_json(self.out / PROFILE, {"seconds": {k: round(self.seconds[k], 3) for k in PHASES},
                                               "wall_s": round(wall, 3), "env_steps": env_steps,
                                               "episodes": pos + 1, "updates": self.step})  # fmt: skip
        self.progress(self)
        return row
