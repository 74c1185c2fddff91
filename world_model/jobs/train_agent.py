"""The online PlaNet loop as a job: flags into configs, then ``world_model.online.OnlineLoop.run()``.

    python scripts/train_agent.py --task cartpole-swingup --env-steps 100000 --out runs/agent

S random seed episodes; then repeat {C model updates; one episode collected with the planner plus
N(0, noise²) action noise, appended to OUT/data/} until N env steps, with an evaluation episode
without noise every E env steps. OUT/curve.csv (env_steps, episodes, train_return, eval_return,
loss, val_reward_mse_openloop, wall_s) and OUT/curve.png follow every episode; OUT/latest.pt
after every C updates. ``--resume`` continues the run in OUT bit for bit (world_model/online/loop.py);
a flag that differs from the run's is refused.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model import recording as _recording
from world_model.cli import ArgumentParser, RunError, StopFlag, UsageError, nonnegative_int, positive_int
from world_model.presets import DEFAULT_PRESET, PRESET_NAMES, loop_preset

CURVE = "curve.csv"  # world_model.online.curve.CURVE, named here without importing torch


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="domain-task, e.g. cartpole-swingup")
    p.add_argument("--env-steps", required=True, type=positive_int, help="total env steps to reach")
    p.add_argument("--out", required=True, type=Path, help="run folder")
    p.add_argument("--preset", choices=PRESET_NAMES, default=None,
                   help=f"model, training and planner settings (default {DEFAULT_PRESET}; with --resume, the run's)")
    p.add_argument("--pixels", action="store_true", help="learn from 64x64 frames instead of proprio vectors")
    p.add_argument("--seed-episodes", type=positive_int, default=5, help="random episodes first (S, default 5)")
    p.add_argument("--updates-per-episode", type=positive_int, default=100, help="model updates per episode (C)")
    p.add_argument("--eval-every", type=positive_int, default=5000, help="env steps between evaluations (E)")
    p.add_argument("--episode-steps", type=positive_int, default=None,
                   help="env steps per episode (default: 1000, or a gym id's max_episode_steps)")
    p.add_argument("--optimizer", default=None, help="planner (default cem)")
    p.add_argument("--horizon", type=positive_int, default=None,
                   help="decisions the planner looks ahead (H; default the preset's)")
    p.add_argument("--population", type=positive_int, default=None,
                   help="candidates per iteration (N; default the preset's)")
    p.add_argument("--elites", type=positive_int, default=None, help="candidates refit to (K; default the preset's)")
    p.add_argument("--iterations", type=positive_int, default=None,
                   help="optimizer iterations per decision (I; default the preset's)")
    p.add_argument("--plan-bf16", choices=("on", "off"), default=None,
                   help="on: imagine with the matmuls in bfloat16 while planning (a CPU with AVX512_BF16; another "
                        "rounding, kept with the run; default off)")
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


def plan_config(args: argparse.Namespace) -> Any:
    """The planner the flags ask for: the preset's budget with --optimizer/--horizon/--population/... applied;
    a misspelled optimizer or a budget it cannot take is refused before the environment is built."""
    from planner import make_optimizer
    from planner.presets import SHARED_OPTIONS
    from world_model.online import PlanConfig
    from world_model.presets import PRESETS

    budget = {k: getattr(args, k) for k in SHARED_OPTIONS if getattr(args, k) is not None}
    try:
        plan = PlanConfig.from_preset(PRESETS[args.preset].planner, args.optimizer or "cem", args.horizon, **budget)
    except ValueError as e:
        raise UsageError(f"--optimizer: {e}") from None
    try:
        make_optimizer(plan.optimizer, shape=(plan.horizon, 1), **plan.options)
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None
    if args.plan_bf16 == "on":
        _cli.check_plan_bf16()
    return replace(plan, bf16=args.plan_bf16 == "on")


def resumed(args: argparse.Namespace, out: Path, spec: Any, plan: Any, device: Any) -> tuple[Any, Any]:
    """The run in OUT/latest.pt and the planner it was trained with; a flag that differs from the run's is
    refused. Runs from before --optimizer, --horizon, --population ... were kept planned with their preset's."""
    from planner.presets import SHARED_OPTIONS
    from world_model.learned.checkpoint import CheckpointError, check_spec, read_checkpoint
    from world_model.learned.training_run import resume_run
    from world_model.online import PlanConfig
    from world_model.presets import PRESETS

    ckpt = out / "latest.pt"
    try:
        payload = read_checkpoint(ckpt)
        check_spec(type(spec)(**payload["spec"]), ckpt, spec.task, spec.obs_shape)
    except (CheckpointError, TypeError, KeyError) as e:
        raise RunError(f"cannot resume from {ckpt}: {e}") from None
    extra = payload["extra"]
    if extra.get("preset") != args.preset:
        raise UsageError(f"--preset {args.preset} differs from the run in {out} ({extra.get('preset')}); "
                         "resume with the same preset")
    saved = PlanConfig.of_run(extra, PRESETS[args.preset].planner, plan.optimizer)
    _cli.refuse_changed("--optimizer", args.optimizer, saved.optimizer, out)
    _cli.refuse_changed("--horizon", args.horizon, saved.horizon, out)
    for k in SHARED_OPTIONS:
        _cli.refuse_changed(f"--{k}", getattr(args, k), saved.options.get(k), out)
    _cli.refuse_changed("--plan-bf16", args.plan_bf16, "on" if saved.bf16 else "off", out)
    if saved.bf16:
        _cli.check_plan_bf16(f"the run in {out} (--plan-bf16 on)")
    try:
        run = resume_run(payload, ckpt, device, lambda c: _cli.train_config_from_args(args, c, resumed_from=out))
    except CheckpointError as e:
        raise RunError(f"cannot resume from {ckpt}: {e}") from None
    _cli.model_config_from_args(args, run.model_config, resumed_from=out)
    return run, saved


def run_preset(args: argparse.Namespace) -> str:
    """``--preset``, else the run's own when resuming one, else ``DEFAULT_PRESET`` (``presets.loop_preset``)."""
    ckpt = Path(args.out) / "latest.pt"
    if args.preset is not None or not (args.resume and ckpt.exists()):
        return loop_preset(args.preset)
    from world_model.learned.checkpoint import CheckpointError, read_checkpoint

    try:
        return loop_preset(None, read_checkpoint(ckpt)["extra"].get("preset"))
    except (CheckpointError, KeyError) as e:
        raise RunError(f"cannot resume from {ckpt}: {e}") from None


def progress_bar(bar: Any) -> Any:
    """The loop's progress callback: env steps, and the newest episode's return, evaluation, loss and updates."""

    def show(loop: Any) -> None:
        bar.update(loop.env_steps - bar.n)
        if not loop.rows:
            return
        r = loop.rows[-1]
        bar.set_postfix(ep=r["episodes"], ret=f"{float(r['train_return']):.0f}",
                        eval=next((f"{float(x['eval_return']):.0f}" for x in reversed(loop.rows)
                                   if x.get("eval_return") not in (None, "")), "-"),
                        loss=f"{loop.last.get('loss', float('nan')):.2f}", upd=loop.step)  # fmt: skip

    return show


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _cli.check_out(args.out)
    _cli.check_task(args.task)

    import torch
    from tqdm import tqdm

    from data.store import DatasetError, DatasetMeta, EpisodeStore, MetaMismatchError
    from world_model.learned.training import NonFiniteLossError
    from world_model.online import LoopConfig, LoopState, OnlineLoop
    from world_model.presets import PRESETS

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; use --device cpu")
    device = torch.device(args.device)
    args.preset = run_preset(args)
    plan = plan_config(args)
    env = _cli.build_env(args.task, seed=args.seed, pixels=args.pixels, episode_steps=args.episode_steps)
    config = _cli.train_config_from_args(args, PRESETS[args.preset].train)
    resuming = args.resume and (Path(args.out) / "latest.pt").exists()  # then the run's heads decide (below)
    model_config = _cli.model_config_from_args(args, PRESETS[args.preset].model, check=not resuming)
    if env.max_decisions + 1 < config.length:
        raise UsageError(f"--episode-steps {env.episode_steps} gives {env.max_decisions} decisions per episode; "
                         f"preset {args.preset} trains on sequences of {config.length} rows, so give at least "
                         f"{(config.length - 1) * env.action_repeat}")
    out = _cli.prepare_out(args.out, resume=args.resume, markers=("latest.pt", CURVE, "data"))
    _cli.unmark_complete(out)
    try:
        store = EpisodeStore.create_or_open(out / "data", DatasetMeta.from_env(env))
    except MetaMismatchError as e:
        raise UsageError(f"--out {out}: {e}") from None
    except DatasetError as e:
        raise _cli.dataset_error(e, out / "data", "--out") from None
    run = None  # a checkpoint exists only after the seed episodes
    if resuming:  # before the progress bar: a refusal is one line
        run, plan = resumed(args, out, store.meta.spec, plan, device)
    schedule = LoopConfig(args.env_steps, args.seed_episodes, args.updates_per_episode, args.eval_every,
                          args.noise, args.seed)  # fmt: skip
    rec = _recording.recording_from_args(args, out, "train_agent", layout="agent")
    with rec, StopFlag() as stop, tqdm(total=args.env_steps, unit="env step", dynamic_ncols=True,
                                  desc=env.task) as bar:  # fmt: skip
        loop = OnlineLoop(env, store, out, model_config=model_config, train_config=config, plan=plan,
                          loop=schedule, preset=args.preset, device=device, recorder=rec,
                          state=LoopState.of(out, run), should_stop=stop, progress=progress_bar(bar),
                          log=bar.write)  # fmt: skip
        try:
            result = loop.run()
        except NonFiniteLossError as e:
            raise RunError(f"{e}; stopped, kept the last good checkpoint {loop.checkpoint}") from None
    final = (f"last eval return {result.last_eval[1]:.1f} at {result.last_eval[0]} env steps" if result.last_eval
             else "no evaluation")  # fmt: skip
    print(f"{env.task}: {result.env_steps} env steps, {result.episodes} episodes, {result.updates} updates, "
          f"{final}, {result.wall_s:.0f} s -> {out / CURVE}")
    _cli.mark_complete(out, "train-agent", result.last_eval[1] if result.last_eval else None,
                       env_steps=result.env_steps, episodes=result.episodes, updates=result.updates,
                       wall_s=result.wall_s)  # fmt: skip
    return 0
