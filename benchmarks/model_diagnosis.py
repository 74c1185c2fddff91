"""Issue 18's diagnosis of a trained model (item 3): plan real episodes with it, then ask what it got wrong.

    python benchmarks/model_diagnosis.py --model benchmarks/six-tasks/models/finger-spin --episodes 2 \\
        --json benchmarks/six-tasks/diagnosis/finger-spin.json

Each episode is planned as the loop's evaluation plans it: CEM at the model's own loop's preset, horizon and
budget (``--preset`` / ``--horizon`` override them), with the value head when the model has one. Then, on the
episode's own decisions (``world_model.learned.diagnosis``):

* the open-loop reward sums over the planner's horizon from every belief, along the actions really executed
  (the prior's mean path and the mean of ``--particles`` sampled paths, as the planner samples), against the
  rewards that came: bias (predicted / true), correlation, RMSE;
* with a value head: V(s_t) against the discounted return that really followed (the value's γ), away from
  the episode's end.

One JSON (atomic) with the settings, the per-episode figures and their means.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data import atomic
from world_model import cli as _cli


def run(model_dir: Path, episodes: int, preset: str | None, particles: int, tail: int | None, seed: int,
        horizon: int | None = None) -> dict[str, Any]:  # fmt: skip
    from planner import make_optimizer
    from planner.mpc import MPC
    from world_model.agents.agent import LatentAgent
    from world_model.learned import diagnosis
    from world_model.learned.checkpoint import load_model, read_checkpoint
    from world_model.learned.training import TrainConfig
    from world_model.online import PlanConfig
    from world_model.presets import PRESETS

    model, spec = load_model(model_dir, expect_task=None)
    model.eval()
    env = _cli.build_env(spec.task, seed=seed, action_repeat=spec.action_repeat)
    if tail is None:
        tail = env.max_decisions // 2
    elif tail >= env.max_decisions:
        raise _cli.UsageError(f"--tail {tail}: {spec.task}'s episodes have {env.max_decisions} decisions; "
                              f"give fewer")  # fmt: skip
    payload = read_checkpoint(model_dir)
    extra = dict(payload.get("extra") or {})
    p, _ = PlanConfig.of_model(extra, preset, "cem", horizon)  # the loop's own horizon and budget, as run_mpc's
    preset = preset or (extra.get("preset") if extra.get("preset") in PRESETS else "cpu")
    opt = make_optimizer("cem", shape=(p.horizon, *env.action_shape), low=env.action_low, high=env.action_high,
                         seed=seed, **p.options)  # fmt: skip
    agent = LatentAgent(model, MPC(opt, warm_start=p.warm_start, seed=seed), seed=seed)
    train = payload.get("train_config") or {}
    discount = model.q_discount if model.q_ensemble is not None else float(train.get("value_discount",
                                                                                       TrainConfig.value_discount))
    rows = []
    for e in range(episodes):
        started = time.perf_counter()
        agent.reset()
        obs = env.reset(seed=seed * 10_007 + e)
        seen, acts, rews = [obs], [np.zeros(env.action_shape, np.float32)], [0.0]
        done = False
        while not done:
            action = agent(obs)
            obs, reward, done = env.step(action)
            seen.append(obs), acts.append(action), rews.append(reward)
        ep = diagnosis.Episode(torch.as_tensor(np.stack(seen)), torch.as_tensor(np.stack(acts)),
                               torch.as_tensor(np.asarray(rews, np.float32)))  # fmt: skip
        row: dict[str, Any] = {"return": float(sum(rews)), "decisions": len(rews) - 1,
                               "seconds": time.perf_counter() - started}  # fmt: skip
        row["open_loop_mean_path"] = diagnosis.open_loop_summary(*diagnosis.open_loop_sums(model, ep, p.horizon))
        row["open_loop_sampled"] = diagnosis.open_loop_summary(
            *diagnosis.open_loop_sums(model, ep, p.horizon, particles=particles, seed=seed + e))
        if model.has_terminal_value:
            row["value"] = diagnosis.value_calibration(model, ep, discount, tail)
        rows.append(row)
        print(f"episode {e}: return {row['return']:.1f}, open-loop bias {row['open_loop_sampled']['bias']:.2f} "
              f"corr {row['open_loop_sampled']['corr']:.2f}", file=sys.stderr)  # fmt: skip

    def mean(path: tuple[str, ...]) -> float:
        vals = []
        for r in rows:
            x: Any = r
            for k in path:
                x = x.get(k) if isinstance(x, dict) else None
            if isinstance(x, float):
                vals.append(x)
        return float(np.nanmean(vals)) if vals else float("nan")

    keys = [("return",)] + [(part, k) for part in ("open_loop_mean_path", "open_loop_sampled")
                            for k in ("bias", "corr", "rmse", "true_mean", "predicted_mean")]  # fmt: skip
    if model.has_terminal_value:
        keys += [("value", k) for k in ("corr", "value_mean", "return_mean", "ratio", "value_std", "return_std")]
    return {
        "task": spec.task, "model": str(model_dir), "preset": preset, "horizon": p.horizon, "particles": particles,
        "value_head": model.has_terminal_value, "q_heads": model.q_ensemble is not None, "value_discount": discount,
        "tail": tail, "seed": seed,
        "episodes": rows, "mean": {".".join(k): mean(k) for k in keys},
        "command": "python " + " ".join(sys.argv),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = _cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="a train-model / train-agent OUT folder")
    p.add_argument("--json", type=Path, required=True, help="where the results go (written atomically)")
    p.add_argument("--episodes", type=_cli.positive_int, default=2, help="real episodes to plan (default 2)")
    p.add_argument("--preset", choices=("cpu", "planet", "tiny"), default=None,
                   help="planning budget (default: the model's own loop's preset, horizon and budget)")
    p.add_argument("--particles", type=_cli.positive_int, default=8, help="sampled paths per window (default 8)")
    p.add_argument("--tail", type=_cli.nonnegative_int, default=None,
                   help="decisions left out at the episode's end for the value's check (default: half)")
    p.add_argument("--horizon", type=_cli.positive_int, default=None,
                   help="plan and predict open loop over H decisions (default: the model's loop's, else the preset's)")
    p.add_argument("--seed", type=_cli.nonnegative_int, default=0)
    p.add_argument("--threads", type=_cli.positive_int, default=1)
    args = p.parse_args(argv)
    if not args.model.is_dir():
        raise _cli.UsageError(f"--model {args.model}: no such folder; give a train-model or train-agent OUT folder")
    _cli.check_out(args.json.parent, "--json", args.json)
    torch.set_num_threads(args.threads)
    from world_model.learned.checkpoint import CheckpointError

    try:
        out = run(args.model, args.episodes, args.preset, args.particles, args.tail, args.seed, args.horizon)
    except CheckpointError as e:
        raise _cli.checkpoint_error(e, args.model) from None
    atomic.write_json(args.json, out)
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    _cli.run_main(main)
