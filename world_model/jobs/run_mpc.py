"""Run the receding-horizon agent on a real dm-control task, planning through a model.

    python scripts/run_mpc.py --task cartpole-swingup --model sim --optimizer cem --episodes 5 --preset cpu
    python scripts/run_mpc.py --model runs/model --optimizer icem --episodes 3

``--model sim`` plans through MuJoCo itself (the true simulator); a folder plans through the RSSM
trained there (``latest.pt``). Every decision the optimizer searches action sequences [N, H, A],
the first action is executed, and the next decision warm-starts from the shifted plan (or starts
afresh, as PlaNet does). Writes OUT/results.json (updated after every episode) and
OUT/recording.rrd (``--rerun``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model import recording as _recording
from world_model.cli import ArgumentParser, UsageError, nonnegative_int, positive_int
from world_model.presets import PRESET_NAMES

RESULTS = "results.json"
#: What only the planner uses: refused with --policy.
PLANNER_FLAGS = ("--optimizer", "--preset", "--horizon", "--population", "--elites", "--iterations", "--warm-start",
                 "--opt", "--noise", "--particles", "--value", "--actor")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, help="domain-task, e.g. cartpole-swingup (default: the model's task)")
    p.add_argument("--model", required=True, help="'sim' (MuJoCo itself) or a train-model OUT folder")
    p.add_argument("--optimizer", default=None, help="a registered optimizer (default cem)")
    p.add_argument("--episodes", type=positive_int, default=5, help="episodes to run (default 5)")
    p.add_argument("--preset", choices=PRESET_NAMES, default=None, help="planning budget (default planet)")
    p.add_argument("--horizon", type=positive_int, default=None, help="decisions planned ahead (H)")
    p.add_argument("--population", type=positive_int, default=None, help="candidates per iteration (N)")
    p.add_argument("--elites", type=positive_int, default=None, help="candidates refit to (K)")
    p.add_argument("--iterations", type=positive_int, default=None, help="optimizer iterations per decision (I)")
    p.add_argument("--warm-start", choices=("on", "off"), default=None, help="shift the last plan (default: preset)")
    p.add_argument("--opt", type=_cli.key_value, action="append", default=None, metavar="KEY=VALUE",
                   help="any other option of the optimizer (repeatable), e.g. --opt temperature=2")
    p.add_argument("--noise", type=float, default=None, help="std of Gaussian noise on executed actions (default 0)")
    p.add_argument("--particles", type=positive_int, default=None,
                   help="imagined rollouts per candidate (model only; default 1)")
    p.add_argument("--value", choices=("on", "off"), default=None,
                   help="a model with a value head: add V(s_H) at the horizon's end (on, default) or score by the "
                        "imagined rewards alone (off)")
    p.add_argument("--actor", choices=("on", "off"), default=None,
                   help="a model with an actor head: its plan is a candidate of every decision (on, default) or not")
    p.add_argument("--policy", type=Path, default=None, help="run this policy_search.py policy.pt, no planning")
    p.add_argument("--policy-prior", type=Path, default=None,
                   help="plan, with this policy's rollout among the candidates and the search started there")
    p.add_argument("--episode-steps", type=positive_int, default=1000, help="env steps per episode (default 1000)")
    p.add_argument("--action-repeat", type=positive_int, default=None, help="with sim: env steps per decision")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of env, planner and noise (default 0)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default torch's; 1 is robust on a busy machine)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where the model plans (default cpu)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/mpc-TASK-OPTIMIZER-TIME)")
    p.add_argument("--video", type=Path, default=None, help="write the first episode as an animated GIF here "
                   "(at most 2 MB: frames are thinned to fit)")
    p.add_argument("--video-size", type=positive_int, default=128, help="the video's frame size in pixels (128)")
    _recording.add_rerun_args(p)
    args = p.parse_args(argv)
    if args.policy is not None:  # a fixed policy acts: nothing of the planner is used, so nothing of it is taken
        planner_flags = [f for f in PLANNER_FLAGS if getattr(args, f.lstrip("-").replace("-", "_")) is not None]
        if planner_flags:
            raise UsageError(f"--policy runs the policy without planning, so {planner_flags[0]} does not apply; "
                             f"drop {', '.join(planner_flags)}")  # fmt: skip
    args.optimizer, args.opt = args.optimizer or "cem", args.opt or []
    args.preset = args.preset or "planet"
    args.noise = 0.0 if args.noise is None else args.noise
    particles_given, args.particles = args.particles is not None, args.particles or 1
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise UsageError(f"--noise must be a finite number >= 0, got {args.noise}")
    if args.model != "sim" and args.action_repeat is not None:
        raise UsageError("--action-repeat applies to --model sim only; a trained model fixes its repeat")
    if args.model == "sim" and args.task is None:
        raise UsageError("--task is required with --model sim")
    for flag, given in (("--value", args.value), ("--actor", args.actor)):
        if args.model == "sim" and given is not None:
            raise UsageError(f"{flag} {given} applies to a trained model only; the simulator has no such head")
    if args.model == "sim" and particles_given:
        raise UsageError("--particles applies to a trained model only; the simulator is deterministic")
    if args.policy is not None and args.policy_prior is not None:
        raise UsageError("give --policy or --policy-prior, not both")
    return args


def build_planner(args: argparse.Namespace, action_shape: tuple[int, ...], low: Any, high: Any,
                  trained: dict[str, Any] | None = None) -> tuple[Any, dict]:
    """The MPC controller the flags ask for, and every planner setting in force.

    ``trained`` is a learned model's checkpoint ``extra``: when it names the preset and optimizer asked for, the
    budget the model was trained with (its horizon and population, elites, iterations) replaces the preset's as
    the default, so a model plans as its loop did unless a flag says otherwise.
    """
    from planner import OPTIMIZERS, make_optimizer
    from planner.mpc import MPC
    from planner.presets import SHARED_OPTIONS, options_for
    from world_model.presets import PRESETS

    if args.optimizer not in OPTIMIZERS:
        raise UsageError(f"--optimizer: unknown {args.optimizer!r}; choose from: {', '.join(OPTIMIZERS)}")
    preset = PRESETS[args.preset].planner
    from_run = (trained is not None and trained.get("preset") == args.preset
                and trained.get("optimizer", "cem") == args.optimizer)
    if from_run:
        budget = {k: int(v) for k, v in trained.get("plan_options", {}).items() if k in SHARED_OPTIONS}
        preset = dataclasses.replace(preset, horizon=int(trained.get("horizon", preset.horizon)), **budget)
    given = {k: getattr(args, k) for k in SHARED_OPTIONS if getattr(args, k) is not None}
    given.update(_cli.opt_overrides(args.opt, {k: f"--{k}" for k in (*SHARED_OPTIONS, "horizon")}))
    try:
        options = options_for(args.optimizer, preset, given)
    except ValueError as e:
        raise UsageError(str(e)) from None
    horizon = args.horizon or preset.horizon
    warm = preset.warm_start if args.warm_start is None else args.warm_start == "on"
    shape = (horizon, *action_shape)
    try:
        opt = make_optimizer(args.optimizer, shape=shape, low=low, high=high, seed=args.seed, device=args.device,
                             **options)
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None
    mpc = MPC(opt, warm_start=warm, noise_std=args.noise, seed=args.seed)
    settings = {"preset": args.preset, "budget": "the model's loop" if from_run else "the preset", "horizon": horizon,
                "warm_start": warm, "noise": args.noise,
                "particles": args.particles, "iterations": opt.iterations, **opt.options}
    return mpc, settings


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = _cli.check_planning_args(args, "mpc")
    if args.video is not None:
        if args.video.suffix.lower() != ".gif":
            raise UsageError(f"--video {args.video}: expected a .gif path (animated GIF is the format written)")
        _cli.check_out(args.video.parent, "--video", args.video)

    import numpy as np
    import torch
    from tqdm import tqdm


    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; use --device cpu")
    model = spec = trained = None
    if args.model != "sim":
        from world_model.learned.checkpoint import CheckpointError, load_run

        try:
            model, spec, trained = load_run(args.model, expect_task=None, device=args.device)
        except CheckpointError as e:
            raise _cli.checkpoint_error(e, args.model) from None
        if args.task is None:
            args.task = spec.task
    repeat = spec.action_repeat if spec is not None else args.action_repeat  # None: PlaNet's default
    env = _cli.build_env(args.task, seed=args.seed, action_repeat=repeat,
                         pixels=spec is not None and spec.obs_kind == "pixels", episode_steps=args.episode_steps)
    repeat = env.action_repeat
    if spec is not None and (spec.task != env.task or tuple(spec.obs_shape) != tuple(env.obs_shape)):
        raise UsageError(
            f"--model {args.model} was trained on {spec.task} with observations {list(spec.obs_shape)}, "
            f"but --task {env.task} gives {list(env.obs_shape)}"
        )
    mpc, settings = build_planner(args, tuple(env.action_shape), env.action_low, env.action_high, trained)
    if model is not None and model.value_head is None and args.value is not None:
        raise UsageError(f"--value {args.value}: the model in {args.model} has no value head "
                         "(trained without --value on)")
    if model is not None and model.actor_head is None and args.actor is not None:
        raise UsageError(f"--actor {args.actor}: the model in {args.model} has no actor head "
                         "(trained without --actor on)")
    if model is not None and model.actor_head is not None and args.actor != "off" and args.policy_prior is not None:
        raise UsageError(f"--policy-prior {args.policy_prior}: the model's actor plans as the prior already; "
                         "add --actor off to use this policy instead")
    if model is not None and model.value_head is not None:
        settings["value"] = args.value != "off"
    if model is not None and model.actor_head is not None:
        settings["actor"] = args.actor != "off"

    from world_model.agents.agent import LatentAgent, SimulatorAgent

    # --threads bounds MuJoCo's rollout threads too (default 2 when torch picks its own count).
    agent = (SimulatorAgent(env, mpc, repeat, nthread=args.threads or 2) if model is None
             else LatentAgent(model, mpc, particles=args.particles, seed=args.seed, value=args.value != "off",
                               actor=args.actor != "off"))
    rollout_threads = agent.evaluator.nthread if model is None else None
    if args.policy is not None or args.policy_prior is not None:
        from world_model.agents.policy_eval import apply_policy_flags

        flag = "--policy" if args.policy is not None else "--policy-prior"
        try:
            agent, mpc = apply_policy_flags(agent, mpc, env, model, policy_file=args.policy,
                                            prior_file=args.policy_prior, seed=args.seed)  # fmt: skip
        except ValueError as e:
            raise UsageError(f"{flag}: {e}") from None
        if args.policy is not None:  # record only what was used: the policy, no planner settings
            settings = {"policy": str(args.policy)}
            args.optimizer = "policy"
        else:
            settings["policy_prior"] = str(args.policy_prior)
    out = _cli.prepare_out(out, markers=(RESULTS,))  # only now: every input above is checked
    _cli.unmark_complete(out)
    results: dict[str, Any] = {
        "task": env.task, "optimizer": args.optimizer, "settings": settings, "model": args.model, "seed": args.seed,
        "action_repeat": repeat, "episode_steps": args.episode_steps,
        "returns": [], "mean": None, "stderr": None, "env_steps": 0, "decisions": 0, "ms_per_decision": None,
        "fallbacks": [], "threads": args.threads,
    }
    if rollout_threads is not None and args.policy is None:
        results["rollout_threads"] = rollout_threads
    plan_ms: list[float] = []
    total = args.episodes * env.max_decisions
    rec = _recording.recording_from_args(args, out, "run_mpc", layout="mpc")
    elites = settings.get("elites")
    try:
        with rec, tqdm(total=total, unit="dec", desc=f"{env.task} {args.optimizer}", dynamic_ncols=True) as bar:
            for episode in range(args.episodes):
                agent.reset()
                obs = env.reset(seed=args.seed * 10_007 + episode)
                ret, done, fallbacks = 0.0, False, 0
                frames = [env.render(args.video_size)] if args.video is not None and episode == 0 else None
                while not done:
                    decision, env_step = results["decisions"], results["env_steps"]
                    action = agent(obs, callback=rec.plan_callback(decision, env_step, elites=elites))
                    plan = mpc.last_plan
                    plan_ms.append(plan.time_ms)
                    evaluator = agent.evaluator  # None for a fixed policy
                    if evaluator is not None:
                        if rec.heavy(decision):
                            rec.log_imagined(decision, env_step, evaluator.rollout, plan=plan.solution)
                        if rec.enabled:
                            rec.log_executed_prediction(decision, env_step, evaluator.rollout, plan.solution)
                    if plan.fallback is not None and bool(plan.fallback.any()):
                        fallbacks += 1
                        rec.log_fallback(decision, env_step)
                    obs, reward, done = env.step(action)
                    ret += reward
                    if frames is not None:
                        frames.append(env.render(args.video_size))
                    rec.log_env(decision, env_step, action=action, reward=reward, episode_return=ret,
                                frame=lambda: env.render(64))
                    results["decisions"] += 1
                    results["env_steps"] += repeat
                    bar.update(1)
                    bar.set_postfix(ep=episode, env_step=results["env_steps"], ret=f"{ret:.1f}",
                                    plan_ms=f"{plan_ms[-1]:.0f}", fallbacks=sum(results["fallbacks"]) + fallbacks)
                if frames is not None:
                    from world_model.video import write_gif

                    fps = 1.0 / (env.dm_env.control_timestep() * repeat)  # real time: one frame per decision
                    args.video.parent.mkdir(parents=True, exist_ok=True)
                    results["video"] = {"path": str(args.video), **write_gif(args.video, frames, fps)}
                    frames = None
                rec.log_eval(results["env_steps"], ret, name="episode_return")
                results["returns"].append(ret)
                results["fallbacks"].append(fallbacks)
                results.update(_cli.episode_summary(results["returns"]), ms_per_decision=float(np.mean(plan_ms)))
                _cli.atomic_write_json(out / RESULTS, results)
    finally:
        agent.close()
    print(
        f"{env.task} {args.optimizer} model={args.model}: return {results['mean']:.1f} ± {results['stderr'] or 0:.1f} "
        f"over {args.episodes} episodes, {results['ms_per_decision']:.0f} ms/decision -> {out / RESULTS}"
    )
    _cli.mark_complete(out, "run-mpc", results["mean"], episodes=len(results["returns"]))
    return 0

