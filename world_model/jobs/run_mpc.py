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
                 "--opt", "--noise", "--particles", "--value", "--actor", "--plan-bf16")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, help="domain-task, e.g. cartpole-swingup (default: the model's task)")
    p.add_argument("--model", required=True, help="'sim' (MuJoCo itself) or a train-model OUT folder")
    p.add_argument("--optimizer", default=None, help="a registered optimizer (default cem)")
    p.add_argument("--episodes", type=positive_int, default=5, help="episodes to run (default 5)")
    p.add_argument("--preset", choices=PRESET_NAMES, default=None,
                   help="planning budget (default: a trained model's own loop's preset, horizon and budget; "
                        "planet for --model sim)")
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
    p.add_argument("--plan-bf16", choices=("on", "off"), default=None,
                   help="a trained model: imagine with the matmuls in bfloat16 (a CPU with AVX512_BF16; default: as "
                        "the model's loop planned)")
    p.add_argument("--actor", choices=("on", "off"), default=None,
                   help="a model with an actor head: its plan is a candidate of every decision (on, default) or not")
    p.add_argument("--policy", type=Path, default=None, help="run this policy_search.py policy.pt, no planning")
    p.add_argument("--policy-prior", type=Path, default=None,
                   help="plan, with this policy's rollout among the candidates and the search started there")
    p.add_argument("--episode-steps", type=positive_int, default=None,
                   help="env steps per episode (default: 1000, or a gym id's max_episode_steps)")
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
    args.noise = 0.0 if args.noise is None else args.noise
    particles_given, args.particles = args.particles is not None, args.particles or 1
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise UsageError(f"--noise must be a finite number >= 0, got {args.noise}")
    _cli.check_model_flags(args.model, args.task, args.action_repeat)
    for flag, given in (("--value", args.value), ("--actor", args.actor), ("--plan-bf16", args.plan_bf16)):
        if args.model == "sim" and given is not None:
            raise UsageError(f"{flag} {given} applies to a trained model only; the simulator has no such head")
    if args.model == "sim" and particles_given:
        raise UsageError("--particles applies to a trained model only; the simulator is deterministic")
    if args.policy is not None and args.policy_prior is not None:
        raise UsageError("give --policy or --policy-prior, not both")
    return args


def model_preset(trained: dict[str, Any]) -> str:
    """The preset a plan without ``--preset`` takes: the trained model's own (its checkpoint's ``extra``; with the
    optimizer the loop used, then its horizon and budget too), else PlaNet's (``--model sim``, or a model that
    names none)."""
    return trained.get("preset") if trained.get("preset") in PRESET_NAMES else "planet"


def build_planner(args: argparse.Namespace, action_shape: tuple[int, ...], low: Any, high: Any,
                  trained: dict[str, Any] | None = None) -> tuple[Any, dict]:
    """The MPC controller the flags ask for, and every planner setting in force.

    ``trained`` is a learned model's checkpoint ``extra``: when it names the preset and optimizer asked for, the
    budget the model was trained with (its horizon and population, elites, iterations) replaces the preset's as
    the default, so a model plans as its loop did unless a flag says otherwise.
    """
    from planner import OPTIMIZERS, make_optimizer
    from planner.mpc import MPC
    from planner.presets import SHARED_OPTIONS
    from world_model.online import PlanConfig

    if args.optimizer not in OPTIMIZERS:
        raise UsageError(f"--optimizer: unknown {args.optimizer!r}; choose from: {', '.join(OPTIMIZERS)}")
    given = {k: getattr(args, k) for k in SHARED_OPTIONS if getattr(args, k) is not None}
    given.update(_cli.opt_overrides(args.opt, {k: f"--{k}" for k in (*SHARED_OPTIONS, "horizon")}))
    try:
        plan, from_run = PlanConfig.of_model(trained or {}, args.preset, args.optimizer, args.horizon, **given)
    except ValueError as e:
        raise UsageError(str(e)) from None
    horizon, options = plan.horizon, plan.options
    warm = plan.warm_start if args.warm_start is None else args.warm_start == "on"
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
    if trained is not None:  # a learned model: the imagination's precision, the model's loop's unless given
        settings["bf16"] = plan.bf16 if args.plan_bf16 is None else args.plan_bf16 == "on"
        if settings["bf16"]:
            _cli.check_plan_bf16("--plan-bf16 on" if args.plan_bf16 else
                                 f"the model in {args.model} plans in bfloat16 (its loop's --plan-bf16 on; "
                                 "--plan-bf16 off plans it in float32), and")  # fmt: skip
    return mpc, settings


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = _cli.check_planning_args(args, "mpc")
    if args.video is not None:
        if args.video.suffix.lower() != ".gif":
            raise UsageError(f"--video {args.video}: expected a .gif path (animated GIF is the format written)")
        _cli.check_out(args.video.parent, "--video", args.video)

    import torch
    from tqdm import tqdm

    from world_model.agents.episodes import EpisodeConfig, EpisodeProgress, play_episodes

    if args.threads:
        torch.set_num_threads(args.threads)
    model, spec, trained = _cli.load_planning_model(args.model, args.device)
    env = _cli.planning_env(args.task, spec, args.model, seed=args.seed, episode_steps=args.episode_steps,
                            action_repeat=args.action_repeat)  # fmt: skip
    args.preset = args.preset or model_preset(trained)
    mpc, settings = build_planner(args, tuple(env.action_shape), env.action_low, env.action_high, trained)
    settings.update(model_heads(args, model))
    agent, mpc, settings = build_agent(args, env, model, mpc, settings)
    optimizer = "policy" if args.policy is not None else args.optimizer
    out = _cli.prepare_out(out, markers=(RESULTS,))  # only now: every input above is checked
    _cli.unmark_complete(out)
    results = _cli.planning_results(env, optimizer, settings, args.model, args.seed, env.episode_steps)
    results.update(fallbacks=[], threads=args.threads)
    if model is None and args.policy is None:
        results["rollout_threads"] = getattr(agent.evaluator, "nthread", 1)  # deep copies step on this thread
    config = EpisodeConfig(episodes=args.episodes, seed=args.seed, video=args.video, video_size=args.video_size)
    rec = _recording.recording_from_args(args, out, "run_mpc", layout="mpc")
    try:
        with rec, tqdm(total=args.episodes * env.max_decisions, unit="dec", desc=f"{env.task} {optimizer}",
                       dynamic_ncols=True) as bar:  # fmt: skip

            def on_decision(p: EpisodeProgress) -> None:
                bar.update(1)
                bar.set_postfix(ep=p.episode, env_step=p.env_steps, ret=f"{p.episode_return:.1f}",
                                plan_ms=f"{p.plan_ms[-1]:.0f}", fallbacks=sum(p.fallbacks) + p.episode_fallbacks)

            def on_episode(p: EpisodeProgress) -> None:  # results.json after every episode
                if p.video is not None:
                    results["video"] = p.video
                results.update(returns=list(p.returns), fallbacks=list(p.fallbacks), decisions=p.decisions,
                               env_steps=p.env_steps, **_cli.episode_summary(p.returns),
                               ms_per_decision=p.ms_per_decision)  # fmt: skip
                _cli.atomic_write_json(out / RESULTS, results)

            play_episodes(agent, mpc, env, config, recorder=rec, elites=settings.get("elites"),
                          on_decision=on_decision, on_episode=on_episode)  # fmt: skip
    finally:
        agent.close()
    print(
        f"{env.task} {optimizer} model={args.model}: return {results['mean']:.1f} ± {results['stderr'] or 0:.1f} "
        f"over {args.episodes} episodes, {results['ms_per_decision']:.0f} ms/decision -> {out / RESULTS}"
    )
    _cli.mark_complete(out, "run-mpc", results["mean"], episodes=len(results["returns"]))
    return 0


def model_heads(args: argparse.Namespace, model: Any) -> dict[str, bool]:
    """``--value`` / ``--actor`` against a trained model's heads (a flag for a head it lacks is refused, and
    ``--policy-prior`` with its actor planning as the prior); the settings in force for the heads it has."""
    if model is None:
        return {}
    if not model.has_terminal_value and args.value is not None:
        raise UsageError(f"--value {args.value}: the model in {args.model} has no value head nor Q heads "
                         "(trained without --value on or --q-heads)")
    if model.actor_head is None and args.actor is not None:
        raise UsageError(f"--actor {args.actor}: the model in {args.model} has no actor head "
                         "(trained without --actor on)")
    if model.actor_head is not None and args.actor != "off" and args.policy_prior is not None:
        raise UsageError(f"--policy-prior {args.policy_prior}: the model's actor plans as the prior already; "
                         "add --actor off to use this policy instead")
    heads = {}
    if model.has_terminal_value:
        heads["value"] = args.value != "off"
    if model.actor_head is not None:
        heads["actor"] = args.actor != "off"
    return heads


def build_agent(args: argparse.Namespace, env: Any, model: Any, mpc: Any,
                settings: dict[str, Any]) -> tuple[Any, Any, dict[str, Any]]:  # fmt: skip
    """The agent that acts (planning through ``model``, or MuJoCo when None; ``--policy``: the policy instead),
    the controller that holds its plans, and the settings in force (``--policy``: the policy's file alone)."""
    from world_model.agents.agent import LatentAgent, SimulatorAgent

    # --threads bounds MuJoCo's rollout threads too (default 2 when torch picks its own count).
    agent = (SimulatorAgent(env, mpc, env.action_repeat, nthread=args.threads or 2) if model is None
             else LatentAgent(model, mpc, particles=args.particles, seed=args.seed, value=args.value != "off",
                               actor=args.actor != "off", bf16=settings.get("bf16", False)))  # fmt: skip
    if args.policy is None and args.policy_prior is None:
        return agent, mpc, settings
    from world_model.agents.policy_eval import apply_policy_flags

    flag = "--policy" if args.policy is not None else "--policy-prior"
    try:
        agent, mpc = apply_policy_flags(agent, mpc, env, model, policy_file=args.policy,
                                        prior_file=args.policy_prior, seed=args.seed)  # fmt: skip
    except ValueError as e:
        raise UsageError(f"{flag}: {e}") from None
    if args.policy is not None:  # record only what was used: the policy, no planner settings
        return agent, mpc, {"policy": str(args.policy)}
    return agent, mpc, {**settings, "policy_prior": str(args.policy_prior)}
