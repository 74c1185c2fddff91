"""The online PlaNet loop: learn a world model while planning through it on a real dm-control task.

    python scripts/train_agent.py --task cartpole-swingup --env-steps 100000 --out runs/agent

S random seed episodes; then repeat {C model updates; one episode collected with the planner plus
N(0, noise²) action noise, appended to OUT/data/} until N env steps, with an evaluation episode
without noise every E env steps. OUT/curve.csv (env_steps, episodes, train_return, eval_return,
loss, val_reward_mse_openloop, wall_s) and OUT/curve.png follow every episode; OUT/latest.pt
after every C updates.

What is on disk decides where a run stands: the episodes in OUT/data (env steps, episodes) and
the checkpoint's update count. Train episode j follows (j + 1)·C updates, so ``--resume`` after a
kill anywhere redoes at most the unfinished episode or the updates since the last checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import time
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model import recording as _recording
from world_model.cli import ArgumentParser, RunError, StopFlag, UsageError, nonnegative_int, positive_int
from world_model.presets import PRESET_NAMES

CURVE = "curve.csv"
COLUMNS = ("env_steps", "episodes", "train_return", "eval_return", "loss", "val_reward_mse_openloop", "wall_s")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="domain-task, e.g. cartpole-swingup")
    p.add_argument("--env-steps", required=True, type=positive_int, help="total env steps to reach")
    p.add_argument("--out", required=True, type=Path, help="run folder")
    p.add_argument("--preset", choices=PRESET_NAMES, default="cpu",
                   help="model, batch and planner sizes (default cpu)")
    p.add_argument("--pixels", action="store_true", help="learn from 64x64 frames instead of proprio vectors")
    p.add_argument("--seed-episodes", type=positive_int, default=5, help="random episodes first (S, default 5)")
    p.add_argument("--updates-per-episode", type=positive_int, default=100, help="model updates per episode (C)")
    p.add_argument("--eval-every", type=positive_int, default=5000, help="env steps between evaluations (E)")
    p.add_argument("--episode-steps", type=positive_int, default=1000, help="env steps per episode (default 1000)")
    p.add_argument("--optimizer", default=None, help="planner (default cem)")
    p.add_argument("--horizon", type=positive_int, default=None,
                   help="decisions the planner looks ahead (H; default the preset's)")
    p.add_argument("--population", type=positive_int, default=None,
                   help="candidates per iteration (N; default the preset's)")
    p.add_argument("--elites", type=positive_int, default=None, help="candidates refit to (K; default the preset's)")
    p.add_argument("--iterations", type=positive_int, default=None,
                   help="optimizer iterations per decision (I; default the preset's)")
    p.add_argument("--noise", type=float, default=0.3, help="exploration noise std (default 0.3)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed (default 0)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default torch's; 1 is robust on a busy machine)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to train and plan")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    _cli.add_train_config_args(p)
    _recording.add_rerun_args(p)
    args = p.parse_args(argv)
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise UsageError(f"--noise must be a finite number >= 0, got {args.noise}")
    return args


def read_curve(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_curve(out: Path, rows: list[dict[str, Any]]) -> None:
    """curve.csv (atomically) and curve.png, returns against env steps."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) in (None, "") else row[k]) for k in COLUMNS})
    _cli.atomic_write_text(out / CURVE, buf.getvalue())

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    for key, style in (("train_return", "o-"), ("eval_return", "s-")):
        pts = [(float(r["env_steps"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
        if pts:
            ax.plot(*zip(*pts, strict=True), style, ms=3, label=key.replace("_", " "))
    ax.set_xlabel("env steps")
    ax.set_ylabel("return")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    plt.close(fig)
    _cli.atomic_write_bytes(out / "curve.png", png.getvalue())


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _cli.check_out(args.out)
    _cli.check_task(args.task)

    import numpy as np
    import torch
    from tqdm import tqdm

    from data.collect import episode_seeds, random_policy, run_episode
    from data.sampler import SequenceSampler
    from data.spec import TaskSpec
    from data.store import DatasetError, DatasetMeta, EpisodeStore, MetaMismatchError
    from planner import make_optimizer
    from planner.mpc import MPC
    from planner.presets import SHARED_OPTIONS, options_for
    from world_model.agents.agent import LatentAgent
    from world_model.learned.checkpoint import (
        CheckpointError,
        capture_rng,
        check_spec,
        read_checkpoint,
        save_checkpoint,
    )
    from world_model.learned.training import (
        BlockSeededBatches,
        NonFiniteLossError,
        evaluate,
        train,
    )
    from world_model.learned.training_run import new_run, resume_run
    from world_model.presets import PRESETS

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; use --device cpu")
    device = torch.device(args.device)
    plan_preset = PRESETS[args.preset].planner
    given_optimizer, args.optimizer = args.optimizer, args.optimizer or "cem"  # a resumed run keeps its own (below)
    horizon = args.horizon or plan_preset.horizon  # and its own budget
    budget = {k: getattr(args, k) for k in SHARED_OPTIONS if getattr(args, k) is not None}
    try:  # before building the environment: a misspelled optimizer or a budget it cannot take is refused at once
        plan_options = options_for(args.optimizer, plan_preset, budget)
    except ValueError as e:
        raise UsageError(f"--optimizer: {e}") from None
    try:
        make_optimizer(args.optimizer, shape=(horizon, 1), **plan_options)
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None
    env = _cli.build_env(args.task, seed=args.seed, pixels=args.pixels, episode_steps=args.episode_steps)
    repeat, S, C = env.action_repeat, args.seed_episodes, args.updates_per_episode
    model_config, config = PRESETS[args.preset].model, PRESETS[args.preset].train
    config = _cli.train_config_from_args(args, config)
    resuming = args.resume and (Path(args.out) / "latest.pt").exists()  # then the run's heads decide (below)
    model_config = _cli.model_config_from_args(args, model_config, check=not resuming)
    if env.max_decisions + 1 < config.length:
        raise UsageError(f"--episode-steps {args.episode_steps} gives {env.max_decisions} decisions per episode; "
                         f"preset {args.preset} trains on sequences of {config.length} rows, so give at least "
                         f"{(config.length - 1) * repeat}")
    out = _cli.prepare_out(args.out, resume=args.resume, markers=("latest.pt", CURVE, "data"))
    _cli.unmark_complete(out)
    try:
        store = EpisodeStore.create_or_open(out / "data", DatasetMeta.from_env(env))
    except MetaMismatchError as e:
        raise UsageError(f"--out {out}: {e}") from None
    except DatasetError as e:
        raise _cli.dataset_error(e, out / "data", "--out") from None
    spec = store.meta.spec
    ckpt = out / "latest.pt"

    def planner_for(index: int, noise: float) -> MPC:
        """Episode ``index``'s controller, seeded by (seed, index) so a resumed run replays it."""
        s = episode_seeds(args.seed, index)[1]
        opt = make_optimizer(args.optimizer, shape=(horizon, *env.action_shape), low=env.action_low,
                             high=env.action_high, seed=s, device=device, **plan_options)
        return MPC(opt, warm_start=plan_preset.warm_start, noise_std=noise, seed=s + 1)

    def play(policy: Any, index: int, stop: StopFlag, record: bool = False) -> dict[str, np.ndarray]:
        """One episode; with ``record`` its planning is logged on the run's decision/env_step timelines."""
        first = store.num_steps  # decisions of the dataset so far: the timelines never restart
        t = [0]

        def act(obs: np.ndarray) -> np.ndarray:
            if stop():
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

        return run_episode(env, act, seed=episode_seeds(args.seed, index)[0])

    rows: list[dict[str, Any]] = [dict(r) for r in read_curve(out / CURVE)]
    wall0 = time.perf_counter()
    wall_before = float(rows[-1]["wall_s"]) if rows else 0.0

    def wall() -> float:
        return round(wall_before + time.perf_counter() - wall0, 1)

    run = None  # a checkpoint exists only after the seed episodes
    if resuming:  # before the progress bar: a refusal is one line
        try:
            payload = read_checkpoint(ckpt)
            check_spec(TaskSpec(**payload["spec"]), ckpt, spec.task, spec.obs_shape)
        except (CheckpointError, TypeError, KeyError) as e:
            raise RunError(f"cannot resume from {ckpt}: {e}") from None
        if payload["extra"].get("preset") != args.preset:
            raise UsageError(f"--preset {args.preset} differs from the run in {out} "
                             f"({payload['extra'].get('preset')}); resume with the same preset")
        args.optimizer = payload["extra"].get("optimizer", args.optimizer)  # runs before it was kept: the flag's
        _cli.refuse_changed("--optimizer", given_optimizer, args.optimizer, out)
        # Runs from before --horizon / --population / ... existed planned with their preset's budget.
        saved_horizon = int(payload["extra"].get("horizon", plan_preset.horizon))
        saved_options = dict(payload["extra"].get("plan_options", options_for(args.optimizer, plan_preset)))
        _cli.refuse_changed("--horizon", args.horizon, saved_horizon, out)
        for k in SHARED_OPTIONS:
            _cli.refuse_changed(f"--{k}", budget.get(k), saved_options.get(k), out)
        horizon, plan_options = saved_horizon, saved_options
        try:
            run = resume_run(payload, ckpt, device,
                             lambda c: _cli.train_config_from_args(args, c, resumed_from=out))
        except CheckpointError as e:
            raise RunError(f"cannot resume from {ckpt}: {e}") from None
        _cli.model_config_from_args(args, run.model_config, resumed_from=out)
        del payload
    rec = _recording.recording_from_args(args, out, "train_agent", layout="agent")
    with rec, StopFlag() as stop, tqdm(total=args.env_steps, unit="env step", dynamic_ncols=True,
                                  desc=env.task) as bar:
        # ---------------------------------------------------------------- seed episodes
        while store.num_episodes < S:
            i = store.num_episodes
            ep = play(random_policy(env, episode_seeds(args.seed, i)[1]), i, stop)
            store.append(ep)
        bar.update(store.num_env_steps - bar.n)
        # ---------------------------------------------------------------- model
        if run is None:
            observations = [store.load(i)["obs"] for i in store.indices()[:S]] if spec.obs_kind == "proprio" else []
            run = new_run(model_config, config, spec, args.seed, device, observations)
        model, model_config, config = run.model, run.model_config, run.config
        adam, generator = run.optimizer, run.generator
        step, last = run.step, dict(run.extra.get("last", {}))
        reward_const = float(np.mean([store.load(i)["reward"][1:].mean() for i in store.indices()[:S]]))
        sampler = SequenceSampler(store, config.batch, config.length, seed=args.seed)

        def save(s: int, skipped: int = 0) -> None:
            save_checkpoint(ckpt, model, model_config, spec, step=s, train_config=config, optimizer=adam,
                            rng=capture_rng({"train": generator}),
                            extra={"preset": args.preset, "optimizer": args.optimizer, "horizon": horizon,
                                   "plan_options": plan_options,
                                   "seed": args.seed, "last": last})

        def postfix() -> None:
            if not rows:
                return
            r = rows[-1]
            bar.set_postfix(ep=r["episodes"], ret=f"{float(r['train_return']):.0f}",
                            eval=next((f"{float(x['eval_return']):.0f}" for x in reversed(rows)
                                       if x.get("eval_return") not in (None, "")), "-"),
                            loss=f"{last.get('loss', float('nan')):.2f}", upd=step)

        def record(pos: int, episode: dict[str, np.ndarray]) -> None:
            """Add the curve row of the episode at dataset position ``pos`` (with its evaluation, if due)."""
            entries = store.entries()
            env_steps = sum(e.steps for e in entries[: pos + 1]) * repeat
            row: dict[str, Any] = {"env_steps": env_steps, "episodes": pos + 1,
                                   "train_return": round(float(episode["reward"].sum()), 2)}
            if pos >= S:  # a planned episode: the model as trained before it
                row["loss"] = round(last.get("loss", float("nan")), 4)
                if "val_reward_mse_openloop" in last:
                    row["val_reward_mse_openloop"] = round(last["val_reward_mse_openloop"], 5)
                before = env_steps - entries[pos].steps * repeat
                if env_steps // args.eval_every > before // args.eval_every or env_steps >= args.env_steps:
                    model.eval()
                    eval_index = 1_000_000 + pos  # evaluation episodes have seeds of their own
                    ev = play(LatentAgent(model, planner_for(eval_index, 0.0), seed=eval_index), eval_index, stop)
                    row["eval_return"] = round(float(ev["reward"].sum()), 2)
                    rec.log_eval(env_steps, row["eval_return"])
                    bar.write(f"env step {env_steps}: eval return {row['eval_return']:.1f}")
            row["wall_s"] = wall()
            rec.log_eval(env_steps, row["train_return"], name="train_return")
            rows.append(row)
            write_curve(out, rows)
            bar.update(store.num_env_steps - bar.n)
            postfix()

        # Rows follow the dataset: drop rows of episodes a kill lost, add those of episodes without one
        # (only the newest can lack its row, and the checkpoint still holds the model that played it).
        rows[:] = [r for r in rows if int(r["episodes"]) <= store.num_episodes]
        for pos in range(len(rows), store.num_episodes):
            record(pos, store.load(store.entries()[pos].index))

        # ---------------------------------------------------------------- the loop
        while store.num_env_steps < args.env_steps:
            j = store.num_episodes - S  # the next train episode
            if step < (j + 1) * C:
                if step == j * C and j > 0:  # the newest episode is not trained on yet: a held-out check
                    newest = store.indices()[-1]
                    held = SequenceSampler(store, config.batch, config.length, seed=args.seed + j,
                                           episodes=[newest])
                    last.update({k: v for k, v in evaluate(model, [held.sample()], reward_const, config).items()
                                 if k == "val_reward_mse_openloop"})
                model.train()
                try:
                    result = train(model, adam, BlockSeededBatches(sampler, args.seed, C, start=step), config,
                                   steps=(j + 1) * C, start_step=step, generator=generator, should_stop=stop)
                except NonFiniteLossError as e:
                    raise RunError(f"{e}; stopped, kept the last good checkpoint {ckpt}") from None
                step = result.step
                last.update(loss=float(result.last.get("loss", float("nan"))))
                rec.log_train(step, {k: v for k, v in last.items() if isinstance(v, float)},
                              env_step=store.num_env_steps)
                save(step)
                if result.stopped:
                    raise KeyboardInterrupt
                continue
            model.eval()
            index = store.num_episodes
            episode = play(LatentAgent(model, planner_for(index, args.noise), seed=index), index, stop, record=True)
            store.append(episode)
            record(index, episode)
    evals = [(r["env_steps"], r["eval_return"]) for r in rows if r.get("eval_return") not in (None, "")]
    final = f"last eval return {float(evals[-1][1]):.1f} at {evals[-1][0]} env steps" if evals else "no evaluation"
    print(f"{env.task}: {store.num_env_steps} env steps, {store.num_episodes} episodes, {step} updates, "
          f"{final}, {wall():.0f} s -> {out / CURVE}")
    _cli.mark_complete(out, "train-agent", float(evals[-1][1]) if evals else None, env_steps=store.num_env_steps,
                       episodes=store.num_episodes, updates=step, wall_s=wall())
    return 0

