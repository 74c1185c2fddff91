"""Benchmark the latent planner at PlaNet settings against this machine's matmul peak, TorchRL and a plain loop.

One process, one model (PlaNet-size RSSM, random weights), one belief; PlaNet's CEM (N=1000, H=12, I=10,
K=100). Two references for the machine's peak, each paired with the planner's timings: torch's one-thread sgemm
(``fraction_of_peak``) and the FMA units' throughput at the kernels' vector width (``fraction_of_fma_peak``, from
``kernels.c``'s ``fma_peak``), the true limit: on AMD CPUs sgemm stays well below it. Contenders are timed
round-robin so drift in the machine's load hits all alike; ratios come from the same run. Prints a table and
writes JSON (``--json``) and the scaling plot (``--plot``).

    python scripts/bench_planner.py --threads 1 --json benchmarks/planner-cpu.json --plot docs/scaling.png
"""

from __future__ import annotations

import io
import os
import platform
import sys
from pathlib import Path

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported

SWEEPS_FULL = {
    "population": [100, 250, 500, 1000, 2000, 4000],
    "horizon": [4, 8, 12, 24, 48],
    "iterations": [1, 2, 5, 10, 20],
    "envs": [1, 2, 4, 8, 16],
}
SWEEPS_QUICK = {"population": [100, 1000, 2000], "horizon": [4, 24], "iterations": [1, 5], "envs": [1, 2]}


def parse(argv: list[str] | None):  # noqa: ANN201 - argparse.Namespace
    p = _cli.ArgumentParser(prog="bench_planner.py", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sweeps, fewer repeats (under a minute)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="where to plan (default cpu)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--plot", type=Path, default=None, help="write the scaling plot (PNG) here")
    p.add_argument("--threads", type=_cli.positive_int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--repeats", type=_cli.positive_int, default=None,
                   help="timed runs per contender at PlaNet settings (default 3, quick 2)")  # fmt: skip
    p.add_argument("--clock", choices=["auto", "wall", "cpu"], default="auto",
                   help="which clock the headline numbers use; auto: process CPU time with 1 thread on the "
                        "CPU (robust on a shared machine), else wall time")  # fmt: skip
    p.add_argument("--no-torchrl", action="store_true", help="skip the TorchRL contender (ratios null)")
    p.add_argument("--pairs", type=_cli.positive_int, default=None,
                   help="adjacent pairs behind each paired ratio (default 15, quick 5)")
    args = p.parse_args(argv)
    for name in ("json", "plot"):
        path = getattr(args, name)
        if path is not None and not path.parent.is_dir():
            raise _cli.UsageError(f"--{name} {path}: folder {path.parent} does not exist")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    import torch
    from tqdm import tqdm

    from world_model.bench import planner_bench as pb
    from world_model.learned import ckernels, fast
    from world_model.learned.fast import DEFAULT_CHUNK

    if args.device == "cuda" and not torch.cuda.is_available():
        raise _cli.UsageError("--device cuda: no CUDA device is available here (use --device cpu)")
    torch.set_num_threads(args.threads)
    clock = args.clock if args.clock != "auto" else ("cpu" if args.threads == 1 and args.device == "cpu" else "wall")
    repeats = args.repeats or (2 if args.quick else 3)
    sweeps = SWEEPS_QUICK if args.quick else SWEEPS_FULL
    base = pb.Problem()
    model = pb.planet_model(device=args.device)
    flops = pb.transition_flops(model)
    trl_version, trl_reason = (None, "skipped (--no-torchrl)") if args.no_torchrl else pb.torchrl_version()
    load_start = os.getloadavg()

    def contenders(problem: pb.Problem, ablation: bool) -> dict:
        fast.clear_caches(model)  # so that the memory measurement counts the fast path's weights and buffers
        belief = pb.random_belief(model, problem.envs)
        out = {"ours": pb.OurPlanner(model, belief, problem)}
        if ablation:
            out["eager"] = pb.OurPlanner(model, belief, problem, kernels=False)
            out["unfused"] = pb.OurPlanner(model, belief, problem, fast=False)
        out["plain"] = pb.PlainLoopPlanner(model, belief, problem)
        if trl_version is not None:
            out["torchrl"] = pb.TorchRLPlanner(model, belief, problem)
        return out

    small = base.but(population=100)
    main_set, small_set = contenders(base, not args.quick), contenders(small, not args.quick)
    small_repeats = repeats + 2
    sweep_repeats = 1 if args.quick else repeats
    steps = (len(main_set) * (repeats + 1) + len(small_set) * (small_repeats + 1)
             + sum(len(v) * sweep_repeats for v in sweeps.values()) + 4)  # fmt: skip
    bar = tqdm(total=steps, desc="bench", unit="run", file=sys.stderr, disable=None)

    peak = pb.matmul_peak(repeats=3 if args.quick else 5, device=args.device)
    fma = pb.fma_peak(repeats=3 if args.quick else 5, threads=args.threads) if args.device == "cpu" else None
    bar.update()
    main_runs = pb.interleaved(main_set, repeats, args.device, on_step=bar.update)
    small_runs = pb.interleaved(small_set, small_repeats, args.device, on_step=bar.update)
    bar.update(len(main_set) + len(small_set))  # the warm-ups
    memory = {name: pb.peak_tensor_memory(fn, args.device) for name, fn in contenders(base, ablation=False).items()}
    memory["process_max_rss_mib"] = pb.process_max_rss_mib()
    peak_again = pb.matmul_peak(repeats=3 if args.quick else 5, device=args.device)  # the peak, after the drift too
    bar.update()
    peak_gflops = max(peak[f"{clock}_gflops"], peak_again[f"{clock}_gflops"])

    # Paired ratios (issue 19): each planner timing next to a peak slice or a rival's timing, a few hundred
    # ms apart; the median of the per-pair ratios survives the machine's drift, which the best-of figures
    # above (a peak taken at the start and the end, minutes from the planner's timings) do not.
    pairs = args.pairs or (5 if args.quick else 15)
    slice_ = pb.peak_slice(device=args.device)
    decision_flops = flops * base.transitions
    peak_pairs = pb.paired(main_set["ours"], slice_, pairs, args.device)
    paired_peak = [decision_flops / a.get(clock) / (slice_.flops / b.get(clock)) for a, b in peak_pairs]
    # The same against the FMA units' own limit (issue 37): on AMD CPUs torch's sgemm is below it.
    fma_run = pb.fma_slice(threads=args.threads) if fma is not None else None
    fma_pairs = pb.paired(main_set["ours"], fma_run, pairs, args.device) if fma_run else []
    paired_fma = [decision_flops / a.get(clock) / (fma_run.flops / b.get(clock)) for a, b in fma_pairs]
    paired_rivals: dict[str, list[float]] = {}
    for label, table, rival in (("torchrl", main_set, "torchrl"), ("torchrl_n100", small_set, "torchrl"),
                                ("plain_loop", main_set, "plain"), ("plain_loop_n100", small_set, "plain")):
        if rival in table:
            got = pb.paired(table["ours"], table[rival], pairs, args.device)
            paired_rivals[label] = [b.get(clock) / a.get(clock) for a, b in got]
    bar.update(2)

    scaling: dict[str, list[dict]] = {}
    for key, values in sweeps.items():
        rows = []
        problems = {value: base.but(**{key: value}) for value in values}
        # round-robin over the sweep's points, so that a slow spell of the shared machine hits one round of
        # several points rather than every repeat of one
        planners = {value: pb.OurPlanner(model, pb.random_belief(model, p.envs), p) for value, p in problems.items()}
        sweep_runs = pb.interleaved(planners, sweep_repeats, args.device, on_step=bar.update, warm_up=False)
        for value, problem in problems.items():
            s = pb.summarize(sweep_runs[value], clock)
            rows.append(
                {
                    key: value,
                    "seconds": s["best_s"],
                    "median_s": s["median_s"],
                    "transitions": problem.transitions,
                    "us_per_transition": pb.per_transition_us(s["best_s"], problem),
                    "fraction_of_peak": flops * problem.transitions / s["best_s"] / 1e9 / peak_gflops,
                }
            )
        fit = pb.fit_overhead([(r["transitions"], r["seconds"]) for r in rows])
        scaling[key] = rows
        scaling[f"{key}_fit"] = [{"fixed_s": fit["fixed_s"], "us_per_transition": fit["per_unit_s"] * 1e6}]
    bar.close()

    main_s = {k: pb.summarize(v, clock) for k, v in main_runs.items()}
    small_s = {k: pb.summarize(v, clock) for k, v in small_runs.items()}
    ours = main_s["ours"]["best_s"]
    gflops = flops * base.transitions / ours / 1e9

    def ratio(table: dict, name: str) -> float | None:
        return table[name]["best_s"] / table["ours"]["best_s"] if name in table else None

    us_1000 = pb.per_transition_us(ours, base)
    us_100 = pb.per_transition_us(small_s["ours"]["best_s"], small)
    def median(label: str) -> float | None:
        return pb.spread(paired_rivals[label])["median"] if label in paired_rivals else None

    result = {
        "decisions_per_s": 1.0 / ours,
        "transitions_per_s": base.transitions / ours,
        "gflops": gflops,
        "matmul_peak_gflops": peak_gflops,
        "fraction_of_peak": pb.spread(paired_peak)["median"],
        "fraction_of_peak_spread": pb.spread(paired_peak),
        "fma_peak_gflops": fma[f"{clock}_gflops"] if fma else None,
        "fraction_of_fma_peak": pb.spread(paired_fma)["median"] if paired_fma else None,
        "fraction_of_fma_peak_spread": pb.spread(paired_fma) if paired_fma else None,
        "sgemm_over_fma_peak": (pb.spread(paired_fma)["median"] / pb.spread(paired_peak)["median"]
                                if paired_fma else None),  # fmt: skip
        "speedup_vs_torchrl": median("torchrl"),
        "speedup_vs_torchrl_n100": median("torchrl_n100"),
        "speedup_vs_plain_loop": median("plain_loop"),
        "speedup_vs_plain_loop_n100": median("plain_loop_n100"),
        "paired_spread": {label: pb.spread(v) for label, v in paired_rivals.items()},
        "method": "paired: median over adjacent (planner, peak slice) or (ours, rival) timings; *_best_of: the "
                  "best planner time over the best peak of two measurements minutes apart (the only figure before "
                  "the paired timings)",
        "fraction_of_peak_best_of": gflops / peak_gflops,
        "speedup_vs_torchrl_best_of": ratio(main_s, "torchrl"),
        "speedup_vs_torchrl_n100_best_of": ratio(small_s, "torchrl"),
        "speedup_vs_plain_loop_best_of": ratio(main_s, "plain"),
        "speedup_vs_plain_loop_n100_best_of": ratio(small_s, "plain"),
        "us_per_transition_n1000": us_1000,
        "us_per_transition_n100": us_100,
        "per_transition_cost_ratio_n100_vs_n1000": us_100 / us_1000,
        "torchrl": {"version": trl_version, "reason_null": trl_reason},
        "scaling": scaling,
        "contenders_n1000": main_s,
        "contenders_n100": small_s,
        "memory_n1000": memory,
        "matmul_peak": {"start": peak, "end": peak_again},
        "fma_peak": {"start": fma, "method": "kernels.c fma_peak: independent FMAs at the kernels' vector width "
                     "(16 lanes: one zmm, or 2 ymm / 4 xmm), on --threads threads; flops per TSC tick is per "
                     "reference cycle, not per core clock"},
        "settings": {
            "problem": vars(base), "flops_per_transition": flops, "device": args.device, "threads": args.threads,
            "clock": clock, "repeats": repeats, "quick": args.quick, "chunk": DEFAULT_CHUNK,
            "c_kernels": "loaded" if ckernels.load() is not None else ckernels.why_not(),
            "kernel_build": ckernels.build_info(), "cpu_simd": ckernels.simd_flags(), "pairs": pairs,
            "model": "RSSM proprio, deter 200, stoch 30, hidden 200, reward head 230-200-200-1, action 1, random",
            "torch": torch.__version__, "python": platform.python_version(), "cpu": ckernels.cpu_model(),
            "cpu_count": os.cpu_count(), "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
            "command": "python scripts/bench_planner.py " + " ".join(sys.argv[1:] if argv is None else argv),
        },
    }  # fmt: skip
    print(_table(result, main_s, small_s))
    if args.json is not None:
        _cli.atomic_write_json(args.json, result)
    if args.plot is not None:
        _cli.atomic_write_bytes(args.plot, _plot(scaling, sweeps, clock, args.threads))
    return 0


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "null" if x is None else format(x, spec)


def _table(r: dict, main_s: dict, small_s: dict) -> str:
    s = r["settings"]
    lines = [
        f"PlaNet CEM (N=1000, H=12, I=10, K=100) on {s['device']}, {s['threads']} thread(s), clock={s['clock']}",
        f"  decisions/s {r['decisions_per_s']:.3f}   transitions/s {r['transitions_per_s']:,.0f}   "
        f"{r['gflops']:.1f} GFLOP/s; paired fraction of the matmul peak {r['fraction_of_peak']:.3f} (quartiles "
        f"{r['fraction_of_peak_spread']['q1']:.3f}-{r['fraction_of_peak_spread']['q3']:.3f}, "
        f"{r['fraction_of_peak_spread']['pairs']} pairs; best-of {r['fraction_of_peak_best_of']:.3f} of "
        f"{r['matmul_peak_gflops']:.1f})",
        f"  paired fraction of the FMA peak {_fmt(r['fraction_of_fma_peak'])} ({_fmt(r['fma_peak_gflops'])} GFLOP/s; "
        f"sgemm reaches {_fmt(r['sgemm_over_fma_peak'])} of it)",
        f"  speedup vs torchrl {_fmt(r['speedup_vs_torchrl'])} (N=100: {_fmt(r['speedup_vs_torchrl_n100'])})   "
        f"vs plain loop {_fmt(r['speedup_vs_plain_loop'])} (N=100: {_fmt(r['speedup_vs_plain_loop_n100'])})",
        f"  per transition: N=1000 {r['us_per_transition_n1000']:.2f} us, N=100 {r['us_per_transition_n100']:.2f} us "
        f"(ratio {r['per_transition_cost_ratio_n100_vs_n1000']:.2f})",
        "",
        f"  {'contender':<10} {'N=1000 s':>10} {'median':>8} {'N=100 ms':>10} {'median':>8} {'peak MiB':>9}",
    ]
    for name in main_s:
        mem = r["memory_n1000"].get(name, {}).get("peak_tensor_mib")
        lines.append(f"  {name:<10} {main_s[name]['best_s']:>10.3f} {main_s[name]['median_s']:>8.3f} "
                     f"{small_s[name]['best_s'] * 1e3:>10.1f} {small_s[name]['median_s'] * 1e3:>8.1f} "
                     f"{_fmt(mem, '.1f'):>9}")  # fmt: skip
    if r["torchrl"]["version"] is None:
        lines.append(f"  torchrl: {r['torchrl']['reason_null']}")
    lines.append("")
    for key, rows in r["scaling"].items():
        if key.endswith("_fit"):
            fit = rows[0]
            lines.append(f"    fit: {fit['fixed_s'] * 1e3:.1f} ms fixed + {fit['us_per_transition']:.2f} us/transition")
            continue
        lines.append(f"  scaling in {key}:")
        for row in rows:
            lines.append(
                f"    {key}={row[key]:<6} {row['seconds']:8.3f} s  "
                f"{row['us_per_transition']:6.2f} us/transition  {row['fraction_of_peak']:.3f} of peak"
            )
    return "\n".join(lines)


def _plot(scaling: dict, sweeps: dict, clock: str, threads: int) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"population": "candidates N", "horizon": "horizon H", "iterations": "iterations I",
              "envs": "environments E planned together"}  # fmt: skip
    from matplotlib.ticker import NullFormatter

    fig, axes = plt.subplots(2, 2, figsize=(9, 7))
    for ax, key in zip(axes.flat, sweeps, strict=True):
        rows = scaling[key]
        x = [r[key] for r in rows]
        y = [r["seconds"] for r in rows]
        ax.loglog(x, y, "o-", label="measured")
        ax.loglog(x, [y[-1] * v / x[-1] for v in x], "--", color="gray", label="linear through the largest")
        ax.set_xticks(x, [str(v) for v in x])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(labels[key])
        ax.set_ylabel(f"seconds per decision ({clock})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(
        f"Latent CEM planning time per decision, the others at PlaNet's N=1000, H=12, I=10\n"
        f"(PlaNet-size RSSM, {threads} thread(s), {clock} clock)"
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()

