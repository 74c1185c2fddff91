"""One decision of the online loop at a trained model's own budget, split into its parts and paired with the
machine's FMA peak (issue 37: where the loop's planning time goes, and how far it is from the machine's limit).

    python benchmarks/decision_bench.py --model benchmarks/six-tasks/models/walker-walk \\
        --json benchmarks/decision-cost/epyc-zen4-walker-walk.json

The agent is ``world_model.api.load_agent``'s, as the loop's training episodes plan: CEM at the model's own loop
budget (its ``extra``: horizon H, population N, elites K, iterations I, warm start) with the loop's exploration
noise, the belief filtered from the task's real observations (the environment is stepped between decisions, not
timed). Each pair times, in an order that turns around every pair:

* ``decision``: ``--decisions`` calls of the agent (filter, I evaluator calls, CEM's refits, the noise);
* ``imagination``: the same decisions' I calls each of the fast path's ``imagine_rewards`` on N rows of H steps
  with the states kept, as ``LatentEvaluator`` calls it (the C kernels where kernels.c builds);
* ``value``: their I calls each of the model's ``terminal_value`` on N states (the value head's torch layers);
* a slice of the FMA peak (``kernels.c``'s ``fma_peak``, as ``bench_planner.py`` pairs the planner).

A decision's FLOPs are I·N·(H·f + v): f the imagined transition's matmul FLOPs (``planner_bench.transition_flops``:
the GRU's input layer, the GRU, the prior and the reward head), v the value head's; the filter step and CEM's own
arithmetic are left out, so each fraction is a lower bound. The medians of the per-pair ratios are
``fraction_of_fma_peak`` (the decision's), ``imagination_fraction_of_fma_peak`` and the shares of a decision spent
in the imagination, in the value head and in the rest. Times are process CPU time (one torch thread).

With ``--compare-bf16`` a second agent of the same model and seed plans the same way with bfloat16 imagination
(train_agent's ``--plan-bf16 on``), its decisions and imagination timed in the same rounds: ``bf16`` gives the
medians of the per-round ratios of their times to the float32 ones'.
"""

from __future__ import annotations

import os
import statistics
import sys
from pathlib import Path
from typing import Any

from data import atomic
from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported


def run(model: Path, decisions: int, pairs: int, noise: float, seed: int, compare_bf16: bool = False) -> dict[str, Any]:
    import numpy as np
    import torch
    from torch import nn

    from world_model import api
    from world_model.bench import planner_bench as pb
    from world_model.learned import ckernels
    from world_model.learned.checkpoint import load_run
    from world_model.learned.fast import draw_noise, fused_weights, imagine_rewards
    from world_model.learned.rssm import LatentState

    rssm, spec, _ = load_run(model)
    variants = {"": False, "bf16_": True} if compare_bf16 else {"": None}  # None: as the model's loop planned
    agents, envs, obs = {}, {}, {}
    for v, bf16 in variants.items():  # one agent and environment each, seeded alike
        envs[v] = _cli.build_env(spec.task, seed=seed, action_repeat=spec.action_repeat)
        agents[v] = api.load_agent(model, envs[v], seed=seed, noise=noise, bf16=bf16)
        obs[v] = {"now": envs[v].reset(seed=seed)}
    agent = agents[""]
    opts = agent.mpc.optimizers[0].options
    H, A = agent.mpc.shape
    N, iters = int(opts["population"]), int(opts["iterations"])

    def decide(v: str) -> pb.Timing:
        cpu = wall = 0.0
        a, env, o = agents[v], envs[v], obs[v]
        for _ in range(decisions):
            t = pb.timed(lambda: o.update(action=a(o["now"])))
            cpu, wall = cpu + t.cpu, wall + t.wall
            o["now"], _, done = env.step(o["action"])
            if done:
                a.reset()
                o["now"] = env.reset()
        return pb.Timing(wall, cpu)

    g = torch.Generator().manual_seed(seed)
    fused = fused_weights(agent.model)
    start = LatentState(torch.randn(1, rssm.deter_size, generator=g).tanh().expand(N, -1),
                        torch.randn(1, rssm.stoch_size, generator=g).expand(N, -1))  # fmt: skip
    actions = torch.rand(N, H, A, generator=g) * 2 - 1
    noise_draw = draw_noise(N, H, rssm.stoch_size, True, g, actions.device, None)
    _, states = imagine_rewards(fused, start, actions, noise_draw, keep_states=True)
    assert states is not None
    last = LatentState(states.deter[:, -1], states.stoch[:, -1])

    def imagine(v: str) -> None:
        for _ in range(decisions * iters):
            imagine_rewards(fused, start, actions, noise_draw, keep_states=True, bf16=agents[v].bf16)

    def value() -> None:
        with torch.no_grad():
            for _ in range(decisions * iters):
                agent.model.terminal_value(last)

    has_value = agent.value and rssm.has_terminal_value
    head = agent.model.value_head if has_value else None
    value_flops = 2 * sum(m.in_features * m.out_features for m in head.modules() if isinstance(m, nn.Linear)) \
        if head is not None else 0  # fmt: skip
    per_transition = pb.transition_flops(agent.model)
    flops = iters * N * (H * per_transition + value_flops)  # one decision's
    fma = pb.fma_slice(threads=1)
    if fma is None:
        raise RuntimeError(f"the FMA peak needs the C kernels: {ckernels.why_not()}")
    parts: dict[str, Any] = {}
    for v in variants:
        parts[v + "decision"] = lambda v=v: decide(v)
        parts[v + "imagination"] = lambda v=v: imagine(v)
    if has_value:
        parts["value"] = value
    parts["fma"] = fma
    order = list(parts)
    for v in variants:  # warm: the agents' caches, the kernels, the first episode's start
        decide(v), imagine(v)
    rows: list[dict[str, float]] = []
    for k in range(pairs):
        row = {}
        for name in order if k % 2 == 0 else order[::-1]:
            got = parts[name]()
            row[name] = (got if isinstance(got, pb.Timing) else pb.timed(parts[name])).cpu
        rows.append(row)

    def med(fn: Any) -> dict[str, float | int]:
        return pb.spread([fn(r) for r in rows])

    def of_peak(r: dict[str, float], part: str, part_flops: float) -> float:
        return part_flops * decisions / r[part] / (fma.flops / r["fma"])  # type: ignore[attr-defined]

    img_flops = iters * N * H * per_transition
    out: dict[str, Any] = {
        "model": str(model), "task": spec.task, "action_repeat": spec.action_repeat,
        "budget": {"horizon": H, "population": N, "elites": int(opts["elites"]), "iterations": iters,
                   "warm_start": agent.mpc.warm_start, "value": has_value, "noise": noise, "bf16": agent.bf16},
        "decisions_per_block": decisions, "pairs": pairs,
        "flops_per_decision": flops, "flops_per_transition": per_transition, "value_flops_per_state": value_flops,
        "ms_per_decision": statistics.median(r["decision"] / decisions * 1e3 for r in rows),
        "ms_per_decision_spread": med(lambda r: r["decision"] / decisions * 1e3),
        "imagination_ms_per_decision": statistics.median(r["imagination"] / decisions * 1e3 for r in rows),
        "value_ms_per_decision": statistics.median(r["value"] / decisions * 1e3 for r in rows) if has_value else None,
        "fma_peak_gflops_median": statistics.median(fma.flops / r["fma"] / 1e9 for r in rows),  # type: ignore[attr-defined]
        "decision_gflops_median": statistics.median(flops * decisions / r["decision"] / 1e9 for r in rows),
        "fraction_of_fma_peak": med(lambda r: of_peak(r, "decision", flops))["median"],
        "fraction_of_fma_peak_spread": med(lambda r: of_peak(r, "decision", flops)),
        "imagination_fraction_of_fma_peak": med(lambda r: of_peak(r, "imagination", img_flops))["median"],
        "share": {
            "imagination": med(lambda r: r["imagination"] / r["decision"]),
            "value": med(lambda r: r["value"] / r["decision"]) if has_value else None,
            "rest": med(lambda r: 1 - (r["imagination"] + r.get("value", 0.0)) / r["decision"]),
        },
    }  # fmt: skip
    if compare_bf16:  # the same decisions with bfloat16 imagination, each timed next to the float32 ones
        out["bf16"] = {
            "ms_per_decision": statistics.median(r["bf16_decision"] / decisions * 1e3 for r in rows),
            "imagination_ms_per_decision": statistics.median(r["bf16_imagination"] / decisions * 1e3 for r in rows),
            "decision_time_ratio": med(lambda r: r["bf16_decision"] / r["decision"]),
            "imagination_time_ratio": med(lambda r: r["bf16_imagination"] / r["imagination"]),
            "fraction_of_fp32_fma_peak": med(lambda r: of_peak(r, "bf16_decision", flops))["median"],
            "share_imagination": med(lambda r: r["bf16_imagination"] / r["bf16_decision"]),
        }
    out.update({"kernels": ckernels.build_info(), "cpu": ckernels.cpu_model(), "cpu_simd": ckernels.simd_flags(),
                "cpu_count": os.cpu_count(), "loadavg": os.getloadavg(), "torch": torch.__version__,
                "numpy": np.__version__})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = _cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="a train-agent OUT folder or a shipped model folder")
    p.add_argument("--json", type=Path, required=True, help="where the results go (written atomically)")
    p.add_argument("--decisions", type=_cli.positive_int, default=50, help="decisions per timed block (default 50)")
    p.add_argument("--pairs", type=_cli.positive_int, default=20, help="timed rounds of the parts (default 20)")
    p.add_argument(
        "--noise",
        type=_cli.nonnegative_float,
        default=0.3,
        help="the loop's exploration noise while planning (default 0.3, the loop's)",
    )
    p.add_argument("--seed", type=_cli.nonnegative_int, default=0)
    p.add_argument("--compare-bf16", action="store_true",
                   help="also time the same decisions with bfloat16 imagination (train_agent's --plan-bf16 on), "
                        "paired with the float32 ones")
    args = p.parse_args(argv)
    if not args.model.is_dir():
        raise _cli.UsageError(f"--model {args.model}: no such folder; give a train-agent OUT or a shipped model folder")
    _cli.check_out(args.json.parent, "--json", args.json)
    import torch

    torch.set_num_threads(1)
    if args.compare_bf16:
        _cli.check_plan_bf16("--compare-bf16")
    result = run(args.model, args.decisions, args.pairs, args.noise, args.seed, args.compare_bf16)
    result["command"] = "python benchmarks/decision_bench.py " + " ".join(sys.argv[1:] if argv is None else argv)
    atomic.write_json(args.json, result)
    r, s = result, result["share"]
    value = s["value"]["median"] if s["value"] else 0.0
    print(
        f"{r['task']}: {r['ms_per_decision']:.2f} ms per decision ({r['flops_per_decision'] / 1e9:.3f} GFLOP), "
        f"{r['fraction_of_fma_peak']:.3f} of the FMA peak ({r['fma_peak_gflops_median']:.1f} GFLOP/s); imagination "
        f"{s['imagination']['median']:.1%} (alone {r['imagination_fraction_of_fma_peak']:.3f} of the peak), "
        f"value {value:.1%}, rest {s['rest']['median']:.1%}"
    )
    if "bf16" in r:
        b = r["bf16"]
        print(f"  bf16 imagination: {b['ms_per_decision']:.2f} ms per decision, "
              f"{b['decision_time_ratio']['median']:.3f}x the float32 decision's time "
              f"(imagination alone {b['imagination_time_ratio']['median']:.3f}x)")  # fmt: skip
    return 0


if __name__ == "__main__":
    _cli.run_main(main)
