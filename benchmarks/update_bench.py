"""A model update's FLOPs and its fraction of the machine's peak, paired and interleaved in one run (issue 37).

    python benchmarks/update_bench.py --data DATA --json benchmarks/update-cost/epyc-zen4.json

DATA is an episode store (e.g. ``collect_data.py --task cheetah-run --episodes 6 --out DATA``). At ``--preset``
(default cpu) one training update (``training.train_step``: the ELBO's forward and backward and Adam, on a batch
of the preset's B x L) is counted once with ``torch.utils.flop_counter.FlopCounterMode`` (matmul FLOPs, 2 per
multiply-add: the elementwise work is left out, so the fraction is a lower bound). Then each update is timed
next to a slice of the FMA peak (``kernels.c``'s ``fma_peak`` at the kernels' vector width) and next to a slice
of torch's sgemm, in ABBA order, as ``bench_planner.py`` pairs the planner: the medians of the per-pair ratios
are ``fraction_of_fma_peak`` and ``fraction_of_sgemm_peak``. One torch thread unless ``--threads``.

With ``--q-heads K`` (and ``--value-updates N``) the update is a model's with TD-MPC2's critic (issue 35), and it is
also timed against the preset's own update, paired the same way: ``versus_preset.time_ratio`` is the median of the
per-pair ratios of their times, ``versus_preset.flops_ratio`` the ratio of their counted FLOPs. With ``--compile``
(train_agent's ``--compile on``) the update runs its observe loop through ``torch.compile`` and is timed against the
preset's eager update the same way (its FLOPs are the eager update's: the same matmuls); the first compile is
timed apart (``compile_s``). With ``--fused`` (train_agent's ``--fused on``) the update runs its observe loop with
the hand-written backward, timed against the eager update the same way (the same matmul FLOPs: its batched weight
gradients do the same multiply-adds as autograd's per-step ones); ``fused_loop`` says whether the loop ran in C
(kernels.c's AVX-512 or AVX2 build) or in torch ops. With ``--bf16`` (train_agent's ``--bf16 on``) it is the fused
update with the world model's matmuls in bfloat16, timed the same way, its FLOPs counted as the eager update's.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported


def main(argv: list[str] | None = None) -> int:
    p = _cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="an episode store (collect_data.py's --out)")
    p.add_argument("--json", type=Path, required=True, help="where the results go (written atomically)")
    p.add_argument("--preset", choices=("cpu", "planet", "tiny", "cpu-value"), default="cpu",
                   help="model and batch (cpu)")
    p.add_argument("--pairs", type=_cli.positive_int, default=30, help="timed updates, each paired (default 30)")
    p.add_argument("--threads", type=_cli.positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--seed", type=_cli.nonnegative_int, default=0)
    p.add_argument("--q-heads", type=_cli.q_heads, default=0, metavar="K",
                   help="time a model with K Q heads and the actor (train_agent's --q-heads) against the preset's")
    p.add_argument("--value-updates", type=_cli.positive_int, default=1, help="with --q-heads: head updates per update")
    p.add_argument("--compile", action="store_true", help="the update with its observe loop compiled, against eager")
    p.add_argument("--fused", action="store_true", help="the update with the hand-written observe backward, against "
                   "eager")
    p.add_argument("--bf16", action="store_true", help="the fused update with its matmuls in bfloat16 (train_agent's "
                   "--bf16 on), against eager")
    args = p.parse_args(argv)
    if sum((args.compile, args.fused, args.bf16)) > 1:
        raise _cli.UsageError("--compile, --fused and --bf16 each time one variant against eager: choose one")
    variant = "--compile" if args.compile else "--fused" if args.fused else "--bf16" if args.bf16 else None
    args.fused = args.fused or args.bf16  # --bf16 is the fused update with bfloat16 matmuls
    if variant and args.q_heads:
        raise _cli.UsageError(f"{variant} times the preset's update against eager: drop --q-heads")
    if args.value_updates != 1 and not args.q_heads:
        raise _cli.UsageError(f"--value-updates {args.value_updates} needs --q-heads")
    _cli.check_out(args.json.parent, "--json", args.json)

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from data.sampler import SequenceSampler
    from data.store import DatasetError, EpisodeStore
    from world_model.bench import planner_bench as pb
    from world_model.learned import ckernels
    from world_model.learned.fused import loop_kernels
    from world_model.learned.training import train_step
    from world_model.learned.training_run import new_run
    from world_model.presets import PRESETS

    torch.set_num_threads(args.threads)
    try:
        store = EpisodeStore.open(args.data)
    except DatasetError as e:
        raise _cli.dataset_error(e, args.data) from None
    preset = PRESETS[args.preset]
    spec = store.meta.spec
    observations = [store.load(i)["obs"] for i in store.indices()] if spec.obs_kind == "proprio" else []
    model_config, train_config = preset.model, preset.train
    if args.q_heads:
        model_config = dataclasses.replace(model_config, q_heads=args.q_heads, actor=True, value=False)
        train_config = dataclasses.replace(train_config, value_updates=args.value_updates)
    if variant:
        train_config = dataclasses.replace(train_config, compile=args.compile, fused=args.fused, bf16=args.bf16)
    if args.bf16:
        _cli.check_bf16(train_config)
    run = new_run(model_config, train_config, spec, args.seed, torch.device("cpu"), observations)
    c_loop = loop_kernels(torch.device("cpu"), torch.float32) is not None  # where --fused runs its loop
    try:
        sampler = SequenceSampler(store, preset.train.batch, preset.train.length, seed=args.seed)
    except ValueError as e:
        raise _cli.UsageError(f"--data {args.data}: {e}") from None

    def updater(r: object) -> Callable[[], None]:
        return lambda: train_step(r.model, r.optimizer, sampler.sample(), r.config, r.generator)  # type: ignore[attr-defined]

    def counted(fn: Callable[[], None]) -> tuple[int, dict[str, int]]:
        for _ in range(3):  # warm-up: Adam's state, the allocator
            fn()
        counter = FlopCounterMode(display=False)
        with counter:
            fn()
        ops = counter.get_flop_counts().get("Global", {})
        return int(counter.get_total_flops()), {str(k): int(v) for k, v in ops.items()}

    update = updater(run)
    compile_s = None
    if args.compile:  # the first call compiles; FlopCounterMode does not see into the compiled graph
        start = time.perf_counter()
        update()
        compile_s = time.perf_counter() - start
    else:
        flops, by_op = counted(update)
    versus = None
    if args.q_heads or variant:
        plain = new_run(preset.model, preset.train, spec, args.seed, torch.device("cpu"), observations)
        plain_update = updater(plain)
        plain_flops, plain_ops = counted(plain_update)
        if args.compile:
            flops, by_op = plain_flops, plain_ops
        elif args.fused and not c_loop:  # the loop in torch ops: counted, the same multiply-adds
            assert abs(flops - plain_flops) <= 1e-2 * plain_flops, (flops, plain_flops)
        elif args.fused:  # the loop in C, which FlopCounterMode cannot see: the same multiply-adds as eager's
            flops, by_op = plain_flops, plain_ops
        clock0 = "cpu" if args.threads == 1 else "wall"
        ratios = [a.get(clock0) / b.get(clock0) for a, b in pb.paired(update, plain_update, args.pairs)]
        versus = {"preset_flops_per_update": plain_flops, "flops_ratio": flops / plain_flops,
                  "time_ratio": pb.spread(ratios)["median"], "time_ratio_spread": pb.spread(ratios)}  # fmt: skip
    fma = pb.fma_slice(seconds=0.1, threads=args.threads)
    if fma is None:
        raise _cli.RunError(f"the C kernels are not available here ({ckernels.why_not()}); the FMA peak needs them")
    sgemm = pb.peak_slice(seconds=0.1)
    clock = "cpu" if args.threads == 1 else "wall"
    fma_pairs = pb.paired(update, fma, args.pairs)
    sgemm_pairs = pb.paired(update, sgemm, args.pairs)
    to_fma = [flops / a.get(clock) / (fma.flops / b.get(clock)) for a, b in fma_pairs]
    to_sgemm = [flops / a.get(clock) / (sgemm.flops / b.get(clock)) for a, b in sgemm_pairs]
    seconds = sorted(a.get(clock) for a, _ in fma_pairs + sgemm_pairs)
    result = {
        "preset": args.preset, "q_heads": args.q_heads, "value_updates": args.value_updates,
        "compile": args.compile, "compile_s": compile_s, "fused": args.fused, "bf16": args.bf16,
        "fused_loop": ("c" if c_loop else "torch") if args.fused else None,
        "versus_preset": versus, "batch": preset.train.batch, "length": preset.train.length, "task": spec.task,
        "flops_per_update": flops, "flops_by_op": by_op,
        "update_s_median": seconds[len(seconds) // 2], "updates_per_s": 1 / seconds[len(seconds) // 2],
        "update_gflops_median": flops / seconds[len(seconds) // 2] / 1e9,
        "fraction_of_fma_peak": pb.spread(to_fma)["median"], "fraction_of_fma_peak_spread": pb.spread(to_fma),
        "fraction_of_sgemm_peak": pb.spread(to_sgemm)["median"],
        "fraction_of_sgemm_peak_spread": pb.spread(to_sgemm),
        "fma_peak_gflops_median": pb.spread([fma.flops / b.get(clock) / 1e9 for _, b in fma_pairs])["median"],
        "sgemm_peak_gflops_median": pb.spread([sgemm.flops / b.get(clock) / 1e9 for _, b in sgemm_pairs])["median"],
        "method": "matmul FLOPs of one train_step (FlopCounterMode, forward + backward); each update timed next to "
                  "an FMA-peak slice and an sgemm slice (ABBA), median of the per-pair ratios",
        "settings": {"threads": args.threads, "clock": clock, "pairs": args.pairs, "seed": args.seed,
                     "cpu": ckernels.cpu_model(), "cpu_simd": ckernels.simd_flags(),
                     "kernel_build": ckernels.build_info(), "torch": torch.__version__,
                     "python": platform.python_version(), "loadavg_end": os.getloadavg(),
                     "command": "python benchmarks/update_bench.py "
                                + " ".join(sys.argv[1:] if argv is None else argv)},
    }  # fmt: skip
    _cli.atomic_write_json(args.json, result)
    if args.compile:
        print(f"compiled: {versus['time_ratio']:.3f}x the eager update's time (first compile {compile_s:.0f} s)")
    elif args.fused:
        print(f"{'bf16' if args.bf16 else 'fused'}: {versus['time_ratio']:.3f}x the eager update's time")
    elif versus is not None:
        print(f"with {args.q_heads} Q heads and {args.value_updates} value update(s): {versus['time_ratio']:.3f}x the "
              f"preset's update time, {versus['flops_ratio']:.3f}x its FLOPs")
    print(f"{spec.task} {args.preset}: {flops / 1e9:.3f} GFLOP per update, {result['updates_per_s']:.1f} updates/s, "
          f"{result['update_gflops_median']:.1f} GFLOP/s = {result['fraction_of_fma_peak']:.3f} of the FMA peak "
          f"({result['fma_peak_gflops_median']:.1f}), {result['fraction_of_sgemm_peak']:.3f} of sgemm's "
          f"({result['sgemm_peak_gflops_median']:.1f}) -> {args.json}")
    return 0


if __name__ == "__main__":
    _cli.run_main(main)
