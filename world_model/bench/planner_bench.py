"""Pieces of the planner speed benchmark (``scripts/bench_planner.py``): contenders, clocks, peak, memory.

Every contender solves the same planning problem, PlaNet's CEM through an RSSM from one belief:
sample N action sequences of H steps from N(μ, σ²) clipped to [-1, 1], imagine them, refit μ, σ to the
top K by predicted return, I times, return the first action of the final mean.

* ``ours``: ``planner.MPC`` + CEM + ``LatentEvaluator`` on the fast path (``world_model.learned.fast``: its C path
  where kernels.c builds);
* ``unfused``: the same planner with ``LatentEvaluator(fast=False)`` (``RSSM.imagine`` then one reward
  call) and ``eager``: the fast path in torch ops (fused weights, row chunks, no C), to show what each
  step buys;
* ``plain``: the textbook loop, step by step through the model's modules with the reward summed
  per step (what REFERENCE.md measured at 0.63-0.67 of the matmul peak);
* ``torchrl``: TorchRL's ``CEMPlanner`` driving the same modules as a ``ModelBasedEnvBase`` with a
  ``WorldModelWrapper`` and a bounded action spec (torchrl is the optional ``bench`` extra).

Times are taken with both clocks: wall (``perf_counter``) and process CPU time (``process_time``).
On a shared machine with one torch thread the CPU clock is the robust one (it does not count the time
other processes hold the core); with several threads only wall time is meaningful.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import planner
from planner.mpc import MPC
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.fast import DEFAULT_CHUNK
from world_model.learned.rssm import RSSM, LatentState

CLOCKS = ("wall", "cpu")
K = TypeVar("K")


@dataclass(frozen=True)
class Problem:
    """One planning problem (PlaNet's by default)."""

    population: int = 1000
    """N, candidates per iteration."""
    horizon: int = 12
    """H, steps per candidate."""
    iterations: int = 10
    """I, CEM iterations per decision."""
    elites: int = 100
    """K, candidates refit to."""
    envs: int = 1
    """E, environments planned together (each from its own belief)."""

    @property
    def transitions(self) -> int:
        """Imagined latent transitions per decision, all environments together."""
        return self.envs * self.population * self.horizon * self.iterations

    def but(self, **changes: int) -> Problem:
        values = {k: getattr(self, k) for k in ("population", "horizon", "iterations", "elites", "envs")}
        values.update(changes)
        values["elites"] = min(values["elites"], values["population"])
        return Problem(**values)


def planet_model(action_dim: int = 1, obs_dim: int = 5, seed: int = 0, device: str = "cpu") -> RSSM:
    """A PlaNet-size RSSM (GRU 200, stochastic 30, hidden 200, reward head 230-200-200-1) with random weights."""
    torch.manual_seed(seed)
    return RSSM("proprio", (obs_dim,), action_dim).to(device).eval()


def random_belief(model: RSSM, envs: int, seed: int = 0) -> LatentState:
    """A belief ``[E]`` of plausible scale (the filter's states are O(1))."""
    g = torch.Generator().manual_seed(seed)
    deter = torch.randn(envs, model.deter_size, generator=g).tanh()
    stoch = torch.randn(envs, model.stoch_size, generator=g)
    return LatentState(deter.to(model.device), stoch.to(model.device))


def transition_flops(model: RSSM) -> int:
    """2 × the multiply-accumulates of every linear/GRU layer evaluated per imagined transition.

    Read from the layer shapes: the GRU input layer, the GRUCell (3 gates on input and hidden), the
    prior and the reward head (evaluated once per imagined state).
    """
    macs = 0
    for seq in (model.pre_gru, model.prior_net, model.reward_head):
        macs += sum(m.in_features * m.out_features for m in seq.modules() if isinstance(m, nn.Linear))
    gru = model.gru
    macs += 3 * gru.hidden_size * (gru.input_size + gru.hidden_size)
    return 2 * macs


# ----------------------------------------------------------------------------- clocks
@dataclass(frozen=True)
class Timing:
    """Seconds by both clocks."""

    wall: float
    cpu: float

    def get(self, clock: str) -> float:
        return self.wall if clock == "wall" else self.cpu


def timed(fn: Callable[[], object]) -> Timing:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return Timing(time.perf_counter() - wall, time.process_time() - cpu)


def summarize(timings: list[Timing], clock: str) -> dict[str, float]:
    """Best (min) and median seconds of repeated runs, by the chosen clock and the other one."""
    out = {"best_s": min(t.get(clock) for t in timings), "median_s": statistics.median(t.get(clock) for t in timings)}
    other = "cpu" if clock == "wall" else "wall"
    out[f"best_{other}_s"] = min(t.get(other) for t in timings)
    out["repeats"] = len(timings)
    return out


def matmul_peak(repeats: int = 5, sizes: tuple[int, ...] = (1024, 2048), device: str = "cpu") -> dict[str, float]:
    """The fp32 matmul peak of this machine with the current thread count: best GFLOP/s by each clock."""
    best = {c: 0.0 for c in CLOCKS}
    by_size: dict[str, float] = {}
    for n in sizes:
        a, b = (torch.randn(n, n, device=device) for _ in range(2))
        out = torch.empty(n, n, device=device)
        torch.mm(a, b, out=out)
        reps = max(1, int(2 * 1024**3 // n**3))  # ~2 GFLOP per timing

        def run(a: Tensor = a, b: Tensor = b, out: Tensor = out, reps: int = reps) -> None:
            for _ in range(reps):
                torch.mm(a, b, out=out)
            _sync(device)

        for _ in range(repeats):
            t = timed(run)
            for c in CLOCKS:
                best[c] = max(best[c], 2 * n**3 * reps / t.get(c) / 1e9)
            by_size[str(n)] = max(by_size.get(str(n), 0.0), 2 * n**3 * reps / t.cpu / 1e9)
    return {"wall_gflops": best["wall"], "cpu_gflops": best["cpu"], "cpu_gflops_by_size": by_size}


def peak_slice(seconds: float = 0.3, n: int = 1024, device: str = "cpu") -> Callable[[], Timing]:
    """A matmul slice of about ``seconds`` (n × n, the size that peaks on these CPUs), for pairing with planner
    timings: call it, and ``2 n^3 reps / t`` is the peak over just that slice."""
    a, b = (torch.randn(n, n, device=device) for _ in range(2))
    out = torch.empty(n, n, device=device)
    t = timed(lambda: (torch.mm(a, b, out=out), _sync(device)))
    reps = max(1, round(seconds / max(t.wall, 1e-6)))

    def run() -> Timing:
        def body() -> None:
            for _ in range(reps):
                torch.mm(a, b, out=out)
            _sync(device)

        return timed(body)

    run.flops = 2 * n**3 * reps  # type: ignore[attr-defined]
    return run


def fma_slice(seconds: float = 0.3, threads: int = 1) -> Callable[[], Timing] | None:
    """The FMA peak over a slice of about ``seconds``: ``kernels.c``'s ``fma_peak`` (independent FMAs at the
    kernels' vector width, nothing else) on ``threads`` threads at once; ``run.flops / t`` is the peak over
    that slice, and ``run.ticks`` the time-stamp counter's ticks of its last call (thread 0). None without the
    C kernels. A true limit of the machine: torch's sgemm, the other reference, is below it on some CPUs."""
    import ctypes
    from concurrent.futures import ThreadPoolExecutor

    from world_model.learned import ckernels

    lib = ckernels.load()
    if lib is None:
        return None
    per_iter = int(lib.fma_peak_flops_per_iter())
    sink = (ctypes.c_float * threads)()

    def call(iters: int, k: int = 0) -> int:  # ctypes lets go of the GIL: the threads run side by side
        return int(lib.fma_peak(iters, ctypes.byref(sink, 4 * k)))

    iters = 1 << 16
    while True:
        t = timed(lambda n=iters: call(n))
        if t.wall > seconds / 8 or iters > 1 << 34:
            break
        iters *= 4
    iters = max(1, round(iters * seconds / max(t.wall, 1e-9)))
    pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def run() -> Timing:
        if pool is None:
            got: list[int] = []
            t = timed(lambda: got.append(call(iters)))
        else:
            got = []
            t = timed(lambda: got.extend(pool.map(call, [iters] * threads, range(threads))))
        run.ticks = got[0]  # type: ignore[attr-defined]
        return t

    run.flops = per_iter * iters * threads  # type: ignore[attr-defined]
    run.flops_per_thread_call = per_iter * iters  # type: ignore[attr-defined]
    run()
    return run


def fma_peak(repeats: int = 5, threads: int = 1) -> dict[str, float] | None:
    """The FMA peak (``fma_slice``): best GFLOP/s by each clock over ``repeats`` slices, and FLOPs per
    time-stamp-counter tick per thread (reference cycles); None without the C kernels."""
    run = fma_slice(threads=threads)
    if run is None:
        return None
    best = {c: 0.0 for c in CLOCKS}
    per_tick = 0.0
    for _ in range(repeats):
        t = run()
        for c in CLOCKS:
            best[c] = max(best[c], run.flops / t.get(c) / 1e9)  # type: ignore[attr-defined]
        if run.ticks:  # type: ignore[attr-defined]
            per_tick = max(per_tick, run.flops_per_thread_call / run.ticks)  # type: ignore[attr-defined]
    return {"wall_gflops": best["wall"], "cpu_gflops": best["cpu"], "flops_per_tsc_tick_per_thread": per_tick,
            "threads": threads}  # fmt: skip


def paired(first: Callable[[], object], second: Callable[[], object], pairs: int,
           device: str = "cpu") -> list[tuple[Timing, Timing]]:  # fmt: skip
    """``pairs`` adjacent timings of ``first`` and ``second`` (ABBA order, so neither always runs first):
    the two of a pair run a few hundred ms apart, so the machine's drift, minutes long, cancels in their
    ratio. ``first`` or ``second`` may return a ``Timing`` itself (a peak slice); otherwise it is timed here."""

    def one(fn: Callable[[], object]) -> Timing:
        got: list[object] = []
        t = timed(lambda: (got.append(fn()), _sync(device)))
        return got[0] if isinstance(got[0], Timing) else t

    out = []
    for k in range(pairs):
        if k % 2 == 0:
            a = one(first)
            b = one(second)
        else:
            b = one(second)
            a = one(first)
        out.append((a, b))
    return out


def spread(values: list[float]) -> dict[str, float | int]:
    """Median, quartiles and range of paired ratios."""
    v = sorted(values)
    q = statistics.quantiles(v, n=4, method="inclusive") if len(v) > 1 else [v[0]] * 3
    return {"median": statistics.median(v), "min": v[0], "q1": q[0], "q3": q[2], "max": v[-1], "pairs": len(v)}


def _sync(device: str | torch.device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


# ----------------------------------------------------------------------------- memory
def peak_tensor_memory(fn: Callable[[], object], device: str = "cpu") -> dict[str, float | str]:
    """Peak bytes of live torch tensors allocated while ``fn`` runs (MiB), from torch.profiler's memory events.

    Every allocation and free is attributed to the innermost op (its self memory) or to a ``[memory]``
    event; their running sum in time order is the live total, its maximum the peak. Tensors alive before
    ``fn`` (weights, caches already built) are not counted; clear caches first to include them. On CUDA,
    the caching allocator's own peak counter over ``fn`` instead (the CPU profiler does not see it).
    """
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
        before = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn()
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - before
        return {"peak_tensor_mib": peak / 2**20, "method": "torch.cuda.max_memory_allocated over one decision "
                "less what was allocated before it, caches cleared first"}  # fmt: skip
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    points = sorted((e.time_range.end, e.self_cpu_memory_usage) for e in prof.events() if e.self_cpu_memory_usage)
    live = peak = 0
    for _, delta in points:
        live += delta
        peak = max(peak, live)
    return {"peak_tensor_mib": peak / 2**20, "method": "torch.profiler(profile_memory=True): max running sum of "
            "tensor allocations minus frees during one decision, caches cleared first"}  # fmt: skip


def process_max_rss_mib() -> float:
    """The process's peak resident memory so far (``resource.getrusage`` ru_maxrss), MiB."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ----------------------------------------------------------------------------- contenders
class OurPlanner:
    """``planner.MPC`` with PlaNet's CEM (re-initialized every decision) over a ``LatentEvaluator``."""

    def __init__(self, model: RSSM, belief: LatentState, problem: Problem, fast: bool = True,
                 chunk: int | None = DEFAULT_CHUNK, seed: int = 0, kernels: bool | None = None) -> None:  # fmt: skip
        self.model, self.belief, self.problem, self.fast, self.chunk = model, belief, problem, fast, chunk
        self.kernels = kernels
        p, A = problem, model.action_dim

        def make(e: int) -> planner.Optimizer:
            return planner.make_optimizer(
                "cem",
                shape=(p.horizon, A),
                seed=seed + e,
                device=model.device,
                population=p.population,
                elites=p.elites,
                iterations=p.iterations,
            )

        self.mpc = MPC(make, envs=p.envs, warm_start=False)
        self.decisions = 0

    def __call__(self) -> Tensor:
        ev = LatentEvaluator(self.model, self.belief, self.problem.horizon, seed=self.decisions, fast=self.fast,
                             chunk=self.chunk, kernels=self.kernels)  # fmt: skip
        self.decisions += 1
        return self.mpc.act(ev)


class PlainLoopPlanner:
    """The textbook CEM loop: sample, roll out step by step through the model's modules, refit."""

    def __init__(self, model: RSSM, belief: LatentState, problem: Problem, seed: int = 0) -> None:
        assert problem.envs == 1, f"the plain loop plans one environment, got envs={problem.envs}"
        self.model, self.belief, self.problem = model, belief, problem
        self.generator = torch.Generator(device=model.device).manual_seed(seed)

    @torch.no_grad()
    def __call__(self) -> Tensor:
        m, p, g = self.model, self.problem, self.generator
        N, H, A, dev = p.population, p.horizon, m.action_dim, m.device
        mean, std = torch.zeros(H, A, device=dev), torch.ones(H, A, device=dev)
        for _ in range(p.iterations):
            actions = (mean + std * torch.randn(N, H, A, generator=g, device=dev)).clamp(-1.0, 1.0)
            deter = self.belief.deter.expand(N, -1)
            stoch = self.belief.stoch.expand(N, -1)
            returns = torch.zeros(N, device=dev)
            for t in range(H):
                deter = m.gru(m.pre_gru(torch.cat([stoch, actions[:, t]], -1)), deter)
                prior_mean, raw = m.prior_net(deter).chunk(2, -1)
                eps = torch.randn(prior_mean.shape, generator=g, device=dev)
                stoch = prior_mean + (F.softplus(raw) + m.min_std) * eps
                returns += m.reward(LatentState(deter, stoch))
            elites = actions[torch.topk(returns, p.elites).indices]
            mean, std = elites.mean(0), elites.std(0, correction=0)
        return mean[0]


def torchrl_version() -> tuple[str | None, str | None]:
    """(torchrl's version, None) or (None, why it cannot be used)."""
    try:
        import torchrl  # noqa: F401
        from torchrl.envs.model_based import ModelBasedEnvBase  # noqa: F401
        from torchrl.modules.planners import CEMPlanner  # noqa: F401
    except Exception as e:  # an incompatible install raises all sorts of errors at import
        return None, f"torchrl not usable: {type(e).__name__}: {e}".splitlines()[0][:200]
    return str(torchrl.__version__), None


class TorchRLPlanner:
    """TorchRL's ``CEMPlanner`` over the same RSSM, as a model-based env (needs the ``bench`` extra)."""

    def __init__(self, model: RSSM, belief: LatentState, problem: Problem) -> None:
        from tensordict import TensorDict
        from tensordict.nn import TensorDictModule
        from torchrl.data import Bounded, Composite, Unbounded
        from torchrl.envs.model_based import ModelBasedEnvBase
        from torchrl.modules import WorldModelWrapper
        from torchrl.modules.planners import CEMPlanner

        assert problem.envs == 1, f"the TorchRL contender plans one environment, got envs={problem.envs}"
        D, S, A, dev = model.deter_size, model.stoch_size, model.action_dim, model.device

        class Transition(nn.Module):
            """(h, z, a) -> (h', z' ~ prior), the RSSM's imagination step."""

            def forward(self, deter: Tensor, stoch: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
                deter = model.gru(model.pre_gru(torch.cat([stoch, action], -1)), deter)
                mean, raw = model.prior_net(deter).chunk(2, -1)
                return deter, mean + (F.softplus(raw) + model.min_std) * torch.randn_like(mean)

        class Reward(nn.Module):
            def forward(self, deter: Tensor, stoch: Tensor) -> Tensor:
                return model.reward_head(torch.cat([deter, stoch], -1))

        start = {"deter": belief.deter[0], "stoch": belief.stoch[0]}

        class RSSMEnv(ModelBasedEnvBase):
            def __init__(self, world_model: nn.Module) -> None:
                super().__init__(world_model, device=dev)
                self.state_spec = Composite(deter=Unbounded((D,)), stoch=Unbounded((S,)))
                self.observation_spec = Composite(deter=Unbounded((D,)), stoch=Unbounded((S,)))
                self.action_spec = Bounded(-1.0, 1.0, (A,), device=dev)  # CEMPlanner clamps through it
                self.reward_spec = Unbounded((1,))

            def _reset(self, tensordict: object = None, **kwargs: object) -> TensorDict:
                return TensorDict(dict(start), batch_size=[], device=dev)

        world = WorldModelWrapper(
            TensorDictModule(Transition(), in_keys=["deter", "stoch", "action"], out_keys=["deter", "stoch"]),
            TensorDictModule(Reward(), in_keys=["deter", "stoch"], out_keys=["reward"]),
        )
        self.env = RSSMEnv(world)
        self.planner = CEMPlanner(self.env, problem.horizon, problem.iterations, problem.population, problem.elites)
        self.state = self.env.reset()

    @torch.no_grad()
    def __call__(self) -> Tensor:
        return self.planner(self.state.clone())["action"]


# ----------------------------------------------------------------------------- runs
def interleaved(
    contenders: dict[K, Callable[[], object]],
    repeats: int,
    device: str = "cpu",
    on_step: Callable[[], None] | None = None,
    warm_up: bool = True,
) -> dict[K, list[Timing]]:
    """Time each contender ``repeats`` times, round-robin, so drift in the machine's load hits all alike.

    With ``warm_up`` each contender runs once untimed first (first-call allocations, caches)."""
    if warm_up:
        for fn in contenders.values():
            fn()
    out: dict[K, list[Timing]] = {k: [] for k in contenders}
    for r in range(repeats):
        names = list(contenders) if r % 2 == 0 else list(reversed(contenders))
        for name in names:
            fn = contenders[name]
            out[name].append(timed(lambda fn=fn: (fn(), _sync(device))))
            if on_step is not None:
                on_step()
    return out


def per_transition_us(seconds: float, problem: Problem) -> float:
    return seconds / problem.transitions * 1e6


def fit_overhead(points: list[tuple[float, float]]) -> dict[str, float]:
    """Least-squares ``seconds = fixed + per_unit × x`` over ``(x, seconds)`` points."""
    n = len(points)
    if n < 2:
        return {"fixed_s": math.nan, "per_unit_s": math.nan}
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    slope = sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else math.nan
    return {"fixed_s": my - slope * mx, "per_unit_s": slope}
