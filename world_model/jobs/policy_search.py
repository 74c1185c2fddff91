"""Search a parametric policy's parameters θ with any registered optimizer, by rollouts in a model.

    python scripts/policy_search.py --task cartpole-swingup --model sim --optimizer cmaes --policy linear \\
        --generations 20 --population 16 --rollouts 4
    python scripts/policy_search.py --model runs/model --optimizer cem --policy mlp --generations 30 \\
        --opt min_std=0.05

Policy search as in Kochenderfer, Wheeler & Wray (ch. 10): Û(θ) is the mean discounted return of m
rollouts (``--rollouts``) of T decisions (``--horizon``) from m start states: fresh episodes' initial
states in MuJoCo (``--model sim``), or beliefs filtered from the model's dataset at random times
(a train-model / train-agent OUT folder; ``--data`` overrides where its dataset is). One generation
is one optimizer iteration over a population of θ ``[N, dim θ]``. The best policy is saved to
OUT/policy.pt (run it with ``run_mpc.py --policy``), evaluated over ``--episodes`` real episodes,
and OUT/results.json gets run-mpc's keys plus the per-generation ``history``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model import recording as _recording
from world_model.agents.search_setup import SearchSpec, build_search
from world_model.cli import (
    ArgumentParser,
    UsageError,
    nonnegative_int,
    positive_float,
    positive_int,
)

RESULTS = "results.json"
POLICY = "policy.pt"
DEFAULT_POPULATION = 32




def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, help="domain-task, e.g. cartpole-swingup (default: the model's task)")
    p.add_argument("--model", required=True, help="'sim' (MuJoCo itself) or a train-model OUT folder")
    p.add_argument("--optimizer", default="cmaes", help="a registered optimizer (default cmaes)")
    p.add_argument("--policy", choices=("linear", "mlp"), default="linear", help="policy kind (default linear)")
    p.add_argument("--hidden", type=positive_int, default=None, help="hidden units of the mlp policy (default 16)")
    p.add_argument("--generations", type=positive_int, default=20, help="optimizer iterations (default 20)")
    p.add_argument("--population", type=positive_int, default=None,
                   help=f"θ per generation (default {DEFAULT_POPULATION} where the optimizer has one)")
    p.add_argument("--elites", type=positive_int, default=None, help="θ kept or refit to per generation")
    p.add_argument("--opt", type=_cli.key_value, action="append", default=[], metavar="KEY=VALUE",
                   help="any other option of the optimizer (repeatable), e.g. --opt min_std=0.05")
    p.add_argument("--rollouts", type=positive_int, default=4, help="m, start states per Û(θ) (default 4)")
    p.add_argument("--horizon", type=positive_int, default=None, help="T, decisions per rollout (default: an episode)")
    p.add_argument("--discount", type=float, default=0.99, help="γ of the searched return (default 0.99)")
    p.add_argument("--bound", type=positive_float, default=3.0, help="θ is searched in [-bound, bound] (default 3)")
    p.add_argument("--episodes", type=positive_int, default=5, help="real episodes to evaluate the result (default 5)")
    p.add_argument("--episode-steps", type=positive_int, default=None,
                   help="env steps per episode (default: 1000, or a gym id's max_episode_steps)")
    p.add_argument("--action-repeat", type=positive_int, default=None, help="with sim: env steps per decision")
    p.add_argument("--data", type=Path, default=None, help="with a model: its dataset (default: the one it names)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of starts, search and episodes (default 0)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch and MuJoCo threads (default 1)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/policy-TASK-OPTIMIZER-TIME)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="1: evaluate here (default); N > 1: split each population over N Ray shards")
    p.add_argument("--address", default=None, help="shard over the Ray cluster at HOST:PORT (or auto) instead")
    _recording.add_rerun_args(p)
    args = p.parse_args(argv)
    if not (0.0 < args.discount <= 1.0):
        raise UsageError(f"--discount must be in (0, 1], got {args.discount}")
    _cli.check_model_flags(args.model, args.task, args.action_repeat)
    if args.model == "sim" and args.data is not None:
        raise UsageError("--data applies to a trained model only")
    if args.hidden is not None and args.policy != "mlp":
        raise UsageError("--hidden applies to --policy mlp only")
    return args


def optimizer_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options the flags give the optimizer; unknown optimizers and options it does not use are refused."""
    from planner import OPTIMIZERS
    from planner.presets import PlannerPreset, options_for

    if args.optimizer not in OPTIMIZERS:
        raise UsageError(f"--optimizer: unknown {args.optimizer!r}; choose from: {', '.join(OPTIMIZERS)}")
    population = args.population or DEFAULT_POPULATION
    preset = PlannerPreset(horizon=1, population=population, elites=max(2, population // 4),
                           iterations=args.generations, warm_start=False)  # fmt: skip
    given = {k: getattr(args, k) for k in ("population", "elites") if getattr(args, k) is not None}
    given.update(_cli.opt_overrides(args.opt, {"population": "--population", "elites": "--elites",
                                               "iterations": "--generations"}))
    try:
        return options_for(args.optimizer, preset, given)
    except ValueError as e:
        raise UsageError(str(e)) from None


def build_optimizer(args: argparse.Namespace, dim: int, options: dict[str, Any]) -> Any:
    """The optimizer over θ ``[dim]`` in ``[-bound, bound]``; bad option values are usage errors."""
    from planner import make_optimizer

    try:
        return make_optimizer(args.optimizer, shape=(dim,), low=-args.bound, high=args.bound, seed=args.seed,
                              **options)  # fmt: skip
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None


def search_spec(args: argparse.Namespace) -> SearchSpec:
    """The ``SearchSpec`` these flags give: what ``build_search`` (here and on each Ray shard) builds from."""
    return SearchSpec(model=args.model, task=args.task, seed=args.seed, episode_steps=args.episode_steps,
                      action_repeat=args.action_repeat, data=args.data, horizon=args.horizon, policy=args.policy,
                      hidden=args.hidden, rollouts=args.rollouts, discount=args.discount,
                      threads=args.threads)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = _cli.check_planning_args(args, "policy")

    import numpy as np
    import torch
    from tqdm import tqdm

    from planner.search import optimize
    from world_model.agents.episodes import episode_seed
    from world_model.policy_files import save_policy

    torch.set_num_threads(args.threads)
    options = optimizer_options(args)
    spec = search_spec(args)
    search = build_search(spec)
    env, policy, repeat, horizon = search.env, search.policy, search.repeat, search.horizon
    opt = build_optimizer(args, policy.dim, options)
    options = dict(opt.options)
    evaluator: Any = search.evaluator
    if args.workers > 1 or args.address:
        from world_model.dist import cluster
        from world_model.dist.sharded import ShardedEvaluator

        ray = cluster.start(args.workers if not args.address else None, args.address)
        # Each shard builds the same evaluator from the spec (paths and seeds, never a pickled model).
        evaluator = ShardedEvaluator(ray, spec, args.workers, local=search.evaluator, on_close=cluster.stop)
    try:
        out = _cli.prepare_out(out, markers=(RESULTS,))  # only now: every input above is checked
        _cli.unmark_complete(out)
    except UsageError:
        if hasattr(evaluator, "close"):
            evaluator.close()
        raise

    settings = {"policy": args.policy, "dim": policy.dim, "hidden": getattr(policy, "hidden", None),
                "generations": args.generations, "rollouts": args.rollouts, "horizon": horizon,
                "discount": args.discount, "bound": args.bound, "starts": search.starts_info, **options}  # fmt: skip
    if search.data is not None:
        settings["data"] = str(search.data)
    results = _cli.planning_results(env, args.optimizer, settings, args.model, args.seed, env.episode_steps)
    results.update(history=[], search=None)

    rec = _open_recording(args, out)
    history: list[dict[str, float]] = results["history"]
    start = time.perf_counter()
    try:
        with tqdm(total=args.generations, unit="gen", desc=f"{env.task} {args.optimizer} {args.policy}",
                  dynamic_ncols=True) as bar:  # fmt: skip

            def on_generation(i: int, candidates: Any, returns: Any, state: Any) -> None:
                finite = returns[torch.isfinite(returns)]
                row = {
                    "generation": i, "population": int(candidates.shape[0]), "evaluations": opt.evaluations,
                    "best": float(finite.max()) if finite.numel() else -math.inf,
                    "mean": float(finite.mean()) if finite.numel() else math.nan,
                    "std": float(finite.std(correction=0)) if finite.numel() else math.nan,
                    "best_so_far": opt.best_return, "seconds": time.perf_counter() - start,
                }  # fmt: skip
                history.append(row)
                rec.log_train(i, {k: row[k] for k in ("best", "mean", "std", "best_so_far")})
                bar.set_postfix(best=f"{row['best']:.1f}", mean=f"{row['mean']:.1f}", std=f"{row['std']:.1f}",
                                evals=row["evaluations"], refresh=False)  # fmt: skip
                bar.update(1)

            result = optimize(opt, evaluator, iterations=args.generations, callback=on_generation)
            # The optimizer's own solution (e.g. a mean never evaluated) against the best θ seen: keep the better.
            pool = torch.stack([result.solution] + ([result.best_candidate] if result.best_candidate is not None
                                                    else []))  # fmt: skip
            scored = evaluator.rollout(pool)
            pick = int(torch.argmax(torch.nan_to_num(scored.returns, nan=-math.inf)))
            theta = pool[pick]
        search_seconds = time.perf_counter() - start
        results["search"] = {
            "evaluations": opt.evaluations + len(pool), "seconds": search_seconds,
            "estimate": float(scored.returns[pick]),
            "estimate_stderr": None if scored.stderr is None else float(scored.stderr[pick]),
            "chosen": "solution" if pick == 0 else "best_candidate",
        }  # fmt: skip
        save_policy(out / POLICY, policy, theta, extra={"task": env.task, "optimizer": args.optimizer,
                                                        "model": args.model})  # fmt: skip

        # The real environment, on the episodes run-mpc uses for the same seed.
        ms: list[float] = []
        for episode in range(args.episodes):
            obs, ret, done = env.reset(seed=episode_seed(args.seed, episode)), 0.0, False
            while not done:
                t0 = time.perf_counter()
                action = policy.act_one(theta, obs).numpy()
                ms.append((time.perf_counter() - t0) * 1000)
                obs, reward, done = env.step(action)
                ret += reward
                results["decisions"] += 1
                results["env_steps"] += repeat
            results["returns"].append(ret)
            rec.log_eval(results["env_steps"], ret)
            results.update(_cli.episode_summary(results["returns"]), ms_per_decision=float(np.mean(ms)))
            _cli.atomic_write_json(out / RESULTS, results)
    finally:
        rec.close()
        if hasattr(evaluator, "close"):
            evaluator.close()
    print(
        f"{env.task} {args.optimizer} {args.policy} policy, model={args.model}: Û {results['search']['estimate']:.1f} "
        f"after {results['search']['evaluations']} evaluations ({search_seconds:.0f} s); real return "
        f"{results['mean']:.1f} ± {results['stderr'] or 0:.1f} over {args.episodes} episodes -> {out / RESULTS}"
    )
    _cli.mark_complete(out, "policy-search", results["mean"], episodes=len(results["returns"]))
    return 0


def _open_recording(args: argparse.Namespace, out: Path) -> Any:
    """The run's rerun recorder (generation stats as ``train/*``, real returns as ``eval_return``)."""
    return _recording.recording_from_args(args, out, "policy_search", layout="train")

