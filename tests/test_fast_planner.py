"""The fast imagination path equals the plain one (rewards, states, returns, the plan CEM picks); bench pieces."""

from __future__ import annotations

import platform
import subprocess
import sys
from collections.abc import Callable

import pytest
import torch
import torch.nn.functional as F
from conftest import HANG_S, ROOT, one_line_error, run_script
from torch import Tensor, nn

import planner
from world_model.bench import planner_bench as pb
from world_model.learned import ckernels, fast
from world_model.learned.evaluators import LatentEvaluator
from world_model.learned.rssm import RSSM, LatentState

H, A = 5, 2


def small_model(seed: int = 0) -> RSSM:
    torch.manual_seed(seed)
    return RSSM("proprio", (3,), A, deter=24, stoch=6, hidden=20, layers=2, embed=8).eval()


def belief(model: RSSM, batch: int, seed: int = 1) -> LatentState:
    g = torch.Generator().manual_seed(seed)
    return LatentState(torch.randn(batch, model.deter_size, generator=g).tanh(),
                       torch.randn(batch, model.stoch_size, generator=g))  # fmt: skip


@pytest.mark.parametrize("sample", [True, False])
@pytest.mark.parametrize("chunk", [None, 4, 7])
def test_imagine_rewards_equals_imagine_then_reward(sample: bool, chunk: int | None) -> None:
    """Same noise, same rewards and states, whatever the chunking (7 does not divide 17)."""
    model, B = small_model(), 17
    start = belief(model, B)
    actions = torch.rand(B, H, A, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.no_grad():
        ref_states = model.imagine(start, actions, sample=sample, generator=torch.Generator().manual_seed(3))
        ref = model.reward(ref_states)
    noise = fast.draw_noise(B, H, model.stoch_size, sample, torch.Generator().manual_seed(3), torch.device("cpu"))
    rewards, states = fast.imagine_rewards(fast.fused_weights(model), start, actions, noise, chunk, keep_states=True)
    assert rewards.shape == (B, H) and states.deter.shape == (B, H, model.deter_size)
    torch.testing.assert_close(rewards, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(states.deter, ref_states.deter, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(states.stoch, ref_states.stoch, rtol=1e-5, atol=1e-5)
    assert not rewards.is_inference()  # callers may use the output freely
    with pytest.raises(AssertionError, match=r"actions must be \[B, H, 2\]"):
        fast.imagine_rewards(fast.fused_weights(model), start, actions[..., :1], noise)


def test_noise_drawn_into_the_cached_buffer_is_the_same_draw() -> None:
    model, B = small_model(), 17
    f, cpu = fast.fused_weights(model), torch.device("cpu")
    fresh = fast.draw_noise(B, H, model.stoch_size, True, torch.Generator().manual_seed(3), cpu)
    buf = fast.noise_buffer(f, B, H)
    into = fast.draw_noise(B, H, model.stoch_size, True, torch.Generator().manual_seed(3), cpu, out=buf)
    assert into.data_ptr() == buf.data_ptr() and fast.noise_buffer(f, B, H) is buf
    assert torch.equal(into, fresh)


@pytest.mark.parametrize("kernels", [None, False])
def test_evaluating_first_under_inference_mode_then_outside_it(kernels: bool | None) -> None:
    """The cached noise and scratch buffers made under inference mode still serve calls outside it."""
    model = small_model(seed=5)  # fresh, so its caches are first filled under inference mode
    start, cands = belief(model, 1), torch.rand(7, H, A, generator=torch.Generator().manual_seed(4)) * 2 - 1
    with torch.inference_mode():
        inside = LatentEvaluator(model, start, H, kernels=kernels).evaluate(cands)
    outside = LatentEvaluator(model, start, H, kernels=kernels).evaluate(cands)
    assert torch.equal(inside, outside)


@pytest.mark.parametrize("kernels", [None, False])
def test_the_fast_path_is_float32_whatever_the_default_dtype(kernels: bool | None) -> None:
    """Buffers handed to C as float32 pointers are float32 even under torch.set_default_dtype(float64)."""
    model, cands = small_model(), torch.rand(7, H, A, generator=torch.Generator().manual_seed(4)) * 2 - 1
    start = belief(model, 1)
    ref = LatentEvaluator(model, start, H, fast=False).evaluate(cands)
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        fast.clear_caches(model)
        got = LatentEvaluator(model, start, H, kernels=kernels).evaluate(cands)
    finally:
        torch.set_default_dtype(before)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


def test_latent_evaluator_fast_equals_plain_with_envs_and_particles() -> None:
    model, E, N = small_model(), 2, 6
    beliefs = belief(model, E)
    cands = torch.rand(E, N, H, A, generator=torch.Generator().manual_seed(4)) * 2 - 1
    kw = {"particles": 3, "discount": 0.9, "seed": 7}
    quick = LatentEvaluator(model, beliefs, H, **kw).rollout(cands)
    plain = LatentEvaluator(model, beliefs, H, fast=False, **kw).rollout(cands)
    assert quick.returns.shape == (E, N) and quick.states.shape == (E, N, H, 3)
    for a, b in ((quick.returns, plain.returns), (quick.rewards, plain.rewards), (quick.stderr, plain.stderr),
                 (quick.states, plain.states)):  # fmt: skip
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_cem_picks_the_same_plan_on_both_paths() -> None:
    """PlaNet's CEM (scaled down) through the fast and the plain evaluator: the same plan for a fixed seed."""
    model = small_model(seed=3)
    start = belief(model, 1, seed=5)
    plans = []
    for use_fast in (True, False):
        opt = planner.make_optimizer("cem", shape=(H, A), seed=0, population=64, elites=8, iterations=4)
        ev = LatentEvaluator(model, start, H, seed=11, fast=use_fast, chunk=24)
        plans.append(planner.optimize(opt, ev))
    torch.testing.assert_close(plans[0].solution, plans[1].solution, rtol=1e-4, atol=1e-5)
    assert plans[0].best_return == pytest.approx(plans[1].best_return, rel=1e-5, abs=1e-5)


def test_fused_weights_follow_parameter_updates() -> None:
    """An optimizer step changes the parameters in place; the cached fused weights must not go stale."""
    model = small_model()
    start = belief(model, 1)
    cands = torch.rand(8, H, A, generator=torch.Generator().manual_seed(0)) * 2 - 1
    before = LatentEvaluator(model, start, H, sample=False).evaluate(cands)
    assert fast.fused_weights(model) is fast.fused_weights(model)  # cached while nothing changes
    with torch.no_grad():
        for p in model.reward_head.parameters():
            p.mul_(2.0)
    after = LatentEvaluator(model, start, H, sample=False).evaluate(cands)
    plain = LatentEvaluator(model, start, H, sample=False, fast=False).evaluate(cands)
    torch.testing.assert_close(after, plain, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(after, before)


def test_unknown_layers_fall_back_to_the_plain_path() -> None:
    model = small_model()
    model.reward_head = nn.Sequential(nn.Linear(model.deter_size + model.stoch_size, 16), nn.ReLU(), nn.Linear(16, 1))
    with pytest.raises(fast.UnsupportedModel, match="reward_head"):
        fast.fuse(model)
    start, cands = belief(model, 1), torch.zeros(4, H, A)
    ev = LatentEvaluator(model, start, H, seed=1)
    torch.testing.assert_close(ev.evaluate(cands), LatentEvaluator(model, start, H, seed=1, fast=False).evaluate(cands))
    assert ev.fast is False


def test_fast_activations_match_torch() -> None:
    x = torch.cat([torch.linspace(-100, 100, 2001), torch.tensor([0.0, -1e-8, 1e-8, 30.0, -30.0, 19.99])])
    x = x.reshape(-1, 3)
    scratch = torch.empty(x.numel())
    torch.testing.assert_close(fast.elu_(x.clone(), scratch), F.elu(x), rtol=0, atol=1e-6)
    torch.testing.assert_close(fast.softplus_(x, torch.empty_like(x)), F.softplus(x), rtol=1e-6, atol=1e-6)


def test_flop_count_from_layer_shapes() -> None:
    """PlaNet's transition: 0.77 MFLOP (REFERENCE.md), the same from the module shapes and the fused weights."""
    model = pb.planet_model()
    flops = pb.transition_flops(model)
    assert flops == 2 * fast.fused_weights(model).macs_per_transition()
    assert flops == 2 * ((30 + 1) * 200 + 3 * 200 * (200 + 200) + 200 * 200 + 200 * 60 + 230 * 200 + 200 * 200 + 200)


def test_bench_contenders_plan_within_bounds() -> None:
    model = small_model()
    problem = pb.Problem(population=32, horizon=H, iterations=2, elites=4)
    start = belief(model, 1)
    contenders = {"ours": pb.OurPlanner(model, start, problem), "plain": pb.PlainLoopPlanner(model, start, problem)}
    if pb.torchrl_version()[0] is not None:
        contenders["torchrl"] = pb.TorchRLPlanner(model, start, problem)
    runs = pb.interleaved(contenders, repeats=1)
    for name, fn in contenders.items():
        action = fn().reshape(-1)
        assert action.shape == (A,) and bool(((action >= -1) & (action <= 1)).all()), (name, action)
        assert len(runs[name]) == 1 and runs[name][0].wall > 0
    calls: list[int] = []
    timed = pb.interleaved({1: lambda: calls.append(1), 2: lambda: calls.append(2)}, repeats=2, warm_up=False)
    assert calls == [1, 2, 2, 1] and [len(v) for v in timed.values()] == [2, 2]  # no untimed runs, alternating
    fit = pb.fit_overhead([(1.0, 3.0), (2.0, 5.0), (4.0, 9.0)])
    assert fit["fixed_s"] == pytest.approx(1.0) and fit["per_unit_s"] == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("args", "needle"),
    [(["--threads", "0"], "--threads"), (["--json", "/nonexistent-dir/x.json"], "/nonexistent-dir"),
     (["--device", "tpu"], "--device")],
)  # fmt: skip
def test_bench_script_rejects_bad_arguments(args: list[str], needle: str) -> None:
    line = one_line_error(run_script("bench_planner", *args, timeout=HANG_S), 2, "bench_planner")
    assert needle in line


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_bench_script_refuses_cuda_without_a_gpu() -> None:
    line = one_line_error(run_script("bench_planner", "--device", "cuda", timeout=HANG_S), 2, "bench_planner")
    assert "no CUDA device" in line


def test_peak_tensor_memory_sees_a_temporary() -> None:
    def burst() -> None:
        x = torch.empty(2**20)  # 4 MiB, freed at once
        del x
        torch.empty(2**18)  # 1 MiB

    assert 4.0 <= pb.peak_tensor_memory(burst)["peak_tensor_mib"] < 6.0


needs_kernels = pytest.mark.skipif(ckernels.load() is None, reason=f"C kernels unavailable: {ckernels.why_not()}")


def c_inputs(model: RSSM, B: int, horizon: int, sample: bool) -> tuple[Tensor, Tensor | None]:
    """Seeded actions ``[B, H, A]`` in [-1, 1] and the prior noise ``[H, B, S]`` (None without sampling)."""
    actions = torch.rand(B, horizon, model.action_dim, generator=torch.Generator().manual_seed(2)) * 2 - 1
    noise = fast.draw_noise(B, horizon, model.stoch_size, sample, torch.Generator().manual_seed(3), torch.device("cpu"))
    return actions, noise


def assert_c_equals_eager(model: RSSM, start: LatentState, horizon: int, sample: bool = True,
                          chunk: int | None = None) -> None:
    """Rewards and imagined states of the C path equal the eager path's to 1e-5."""
    f = fast.fused_weights(model)
    actions, noise = c_inputs(model, start.deter.shape[0], horizon, sample)
    r0, s0 = fast.imagine_rewards(f, start, actions, noise, chunk, keep_states=True, kernels=False)
    r1, s1 = fast.imagine_rewards(f, start, actions, noise, chunk, keep_states=True, kernels=True)
    torch.testing.assert_close(r1, r0, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(s1.deter, s0.deter, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(s1.stoch, s0.stoch, rtol=1e-5, atol=1e-5)


@needs_kernels
@pytest.mark.parametrize("sample", [True, False])
@pytest.mark.parametrize(("B", "chunk"), [(17, None), (17, 7), (53, None)])
def test_c_kernels_equal_the_eager_fast_path(sample: bool, B: int, chunk: int | None) -> None:
    """Sizes that are not multiples of the kernel's 16-column blocks, nor B of its 12-row micro-tiles."""
    model = small_model()
    assert_c_equals_eager(model, belief(model, B), H, sample, chunk)


@needs_kernels
def test_c_kernels_read_a_broadcast_belief_without_a_copy(monkeypatch: pytest.MonkeyPatch) -> None:
    """One belief expanded over the rows (row stride 0, as LatentEvaluator passes it) gives what its copy does."""
    model, B = small_model(), 29
    f, one = fast.fused_weights(model), belief(model, 1)
    wide = LatentState(one.deter.expand(B, -1), one.stoch.expand(B, -1))
    assert wide.deter.stride(0) == 0
    actions, noise = c_inputs(model, B, H, True)
    r0, s0 = fast.imagine_rewards(f, LatentState(*(x.contiguous() for x in wide)), actions, noise, keep_states=True,
                                  kernels=True)  # fmt: skip
    copied: list[tuple[int, ...]] = []
    real = torch.Tensor.contiguous

    def spy(self: Tensor, *args: object, **kwargs: object) -> Tensor:
        if self.dim() == 2 and self.stride(0) == 0:
            copied.append(tuple(self.shape))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "contiguous", spy)
    r1, s1 = fast.imagine_rewards(f, wide, actions, noise, keep_states=True, kernels=True)
    assert not copied, f"the broadcast belief was copied: {copied}"
    assert torch.equal(r1, r0) and torch.equal(s1.deter, s0.deter) and torch.equal(s1.stoch, s0.stoch)


@needs_kernels
@pytest.mark.parametrize("threads", [2, 3])
def test_c_kernels_split_rows_over_torch_threads(threads: int) -> None:
    """With several torch threads the row blocks run as ranges on a pool: the same numbers as one call."""
    model, B = small_model(), 233  # 2 threads: 2 blocks of 120 rows; 3: 3 of 84 (the last one short)
    f, start = fast.fused_weights(model), belief(model, B)
    actions, noise = c_inputs(model, B, H, True)
    r1, s1 = fast.imagine_rewards(f, start, actions, noise, keep_states=True, kernels=True)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        r2, s2 = fast.imagine_rewards(f, start, actions, noise, keep_states=True, kernels=True)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(r2, r1) and torch.equal(s2.deter, s1.deter) and torch.equal(s2.stoch, s1.stoch)


@needs_kernels
@pytest.mark.parametrize("deter", [5, 27, 32, 40])
def test_c_kernels_equal_the_eager_fast_path_at_other_gru_sizes(deter: int) -> None:
    """GRU widths under one 16-unit block, with a last block 11 or 8 wide, and a multiple of 16."""
    torch.manual_seed(0)
    model = RSSM("proprio", (3,), A, deter=deter, stoch=6, hidden=20, layers=2, embed=8).eval()
    assert_c_equals_eager(model, belief(model, 29), H)


@needs_kernels
def test_c_kernels_equal_the_eager_fast_path_at_planet_size() -> None:
    """GRU 200, stochastic 30, hidden 200: 12.5 column blocks per layer, a 60-wide prior output, 6 actions."""
    model = pb.planet_model(action_dim=6)
    assert_c_equals_eager(model, pb.random_belief(model, 61), 4)


@needs_kernels
@pytest.mark.parametrize("rows", [61, 24])
def test_gru_k_chunks_keep_each_sum_in_k_order_bit_for_bit(monkeypatch: pytest.MonkeyPatch, tmp_path,
                                                           rows: int) -> None:  # noqa: ANN001
    """GRU phases taken in K chunks (-DGRU_KC=23: eight of 23 and one of 16 at 200 units) give this build's
    rewards and states bit for bit: the chunks carry the sums, whose order stays k's."""
    model = pb.planet_model(action_dim=6)
    start, f = pb.random_belief(model, rows), fast.fused_weights(model)
    actions, noise = c_inputs(model, rows, 3, True)
    before = fast.imagine_rewards(f, start, actions, noise, keep_states=True, kernels=True)
    monkeypatch.setenv("LATENT_MPC_CFLAGS", "-DGRU_KC=23")
    monkeypatch.setenv("LATENT_MPC_CACHE", str(tmp_path))
    monkeypatch.setattr(ckernels, "_state", {})
    assert ckernels.load() is not None and ckernels.build_info()["gru_kc"] == 23, ckernels.why_not()
    r, s = fast.imagine_rewards(f, start, actions, noise, keep_states=True, kernels=True)
    assert torch.equal(r, before[0]) and torch.equal(s.deter, before[1].deter) and torch.equal(s.stoch,
                                                                                                before[1].stoch)


@needs_kernels
def test_c_kernels_keep_nan_and_match_torch_activations() -> None:
    """Over a wide input range, and a NaN weight in the GRU gives NaN rewards (not finite garbage)."""
    model = small_model()
    with torch.no_grad():
        model.reward_head[0].bias[0] = 50.0  # large pre-activations through the head's ELU
    B = 9
    start, actions = belief(model, B), torch.linspace(-1, 1, B * H * A).reshape(B, H, A)
    f = fast.fused_weights(model)
    r0, _ = fast.imagine_rewards(f, start, actions, None, kernels=False)
    r1, _ = fast.imagine_rewards(f, start, actions, None, kernels=True)
    torch.testing.assert_close(r1, r0, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        model.gru.weight_hh[3, 0] = float("nan")
    rewards, _ = fast.imagine_rewards(fast.fused_weights(model), start, actions, None, kernels=True)
    assert torch.isnan(rewards).all(), rewards


NAN_PLACES = {
    "GRU input layer (ELU)": lambda m, noise, start: m.pre_gru[0].weight.data.__setitem__((0, 0), float("nan")),
    "GRU recurrent weight": lambda m, noise, start: m.gru.weight_hh.data.__setitem__((3, 0), float("nan")),
    "prior std (softplus)": lambda m, noise, start: m.prior_net[-1].weight.data.__setitem__((m.stoch_size, 0),
                                                                                           float("nan")),
    "reward head (ELU)": lambda m, noise, start: m.reward_head[0].weight.data.__setitem__((0, 0), float("nan")),
    "one row's belief": lambda m, noise, start: start.deter.__setitem__((2, 0), float("nan")),
    "one row's noise": lambda m, noise, start: noise.__setitem__((1, 4, 0), float("nan")),
}


def eager_and_c_rewards(spoil: Callable[[RSSM, Tensor, LatentState], None]) -> tuple[Tensor, Tensor]:
    """Rewards of the eager and the C path from the same inputs after ``spoil(model, noise, start)``."""
    model, B = small_model(), 9
    start = belief(model, B)
    actions, noise = c_inputs(model, B, H, True)
    spoil(model, noise, start)
    f = fast.fused_weights(model)
    r0, _ = fast.imagine_rewards(f, start, actions, noise, kernels=False)
    r1, _ = fast.imagine_rewards(f, start, actions, noise, kernels=True)
    return r0, r1


@needs_kernels
@pytest.mark.parametrize("place", list(NAN_PLACES))
def test_c_kernels_give_nan_wherever_eager_torch_does(place: str) -> None:
    """A NaN in any layer's weights, a start state or the noise reaches the same rewards on both paths
    (the clamps in the C activations must not turn it into finite numbers)."""
    r0, r1 = eager_and_c_rewards(NAN_PLACES[place])
    assert torch.isnan(r0).any(), "the NaN should reach some reward"
    assert torch.equal(torch.isnan(r1), torch.isnan(r0)), (torch.isnan(r1), torch.isnan(r0))
    torch.testing.assert_close(r1[~torch.isnan(r0)], r0[~torch.isnan(r0)], rtol=1e-5, atol=1e-5)


INF_PLACES = {
    "+inf GRU input bias (ELU)": lambda m, noise, start: m.pre_gru[0].bias.data.__setitem__(0, float("inf")),
    "-inf GRU input bias (ELU)": lambda m, noise, start: m.pre_gru[0].bias.data.__setitem__(0, -float("inf")),
    "+inf GRU gate bias": lambda m, noise, start: m.gru.bias_ih.data.__setitem__(1, float("inf")),
    "-inf prior std bias (softplus)": lambda m, noise, start: m.prior_net[-1].bias.data.__setitem__(m.stoch_size,
                                                                                                   -float("inf")),
}


@needs_kernels
@pytest.mark.parametrize("place", list(INF_PLACES))
def test_c_kernels_treat_an_infinity_as_eager_torch_does(place: str) -> None:
    """Saturated activations (sigmoid, tanh, ELU, softplus of ±inf) are finite where torch's are."""
    r0, r1 = eager_and_c_rewards(INF_PLACES[place])
    assert torch.isfinite(r0).all(), "torch saturates these: its rewards stay finite"
    torch.testing.assert_close(r1, r0, rtol=1e-5, atol=1e-5, equal_nan=True)


@needs_kernels
@pytest.mark.skipif(platform.machine() != "x86_64", reason="-mno-avx512f is an x86 flag")
def test_c_kernels_portable_build_without_avx512(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """The kernels' scalar fallback (what machines without AVX-512 run) is tested on this one too."""
    monkeypatch.setenv("LATENT_MPC_CFLAGS", "-mno-avx512f")
    monkeypatch.setenv("LATENT_MPC_CACHE", str(tmp_path))
    monkeypatch.setattr(ckernels, "_state", {})
    assert ckernels.load() is not None, ckernels.why_not()
    for sample in (True, False):
        test_c_kernels_equal_the_eager_fast_path(sample, 53, None)
    test_c_kernels_keep_nan_and_match_torch_activations()
    for place in NAN_PLACES:
        test_c_kernels_give_nan_wherever_eager_torch_does(place)
    for place in INF_PLACES:
        test_c_kernels_treat_an_infinity_as_eager_torch_does(place)


@needs_kernels
def test_the_fma_peak_kernel_does_the_flops_it_counts() -> None:
    """kernels.c's fma_peak: every chain converges to b / (1 - a) = 2 exactly, so the lanes' sum is 2 per lane of
    every chain, which is flops_per_iter / 2 FMAs x 2; the timed slice counts iters x that, on each thread."""
    import ctypes

    lib = ckernels.load()
    per_iter = int(lib.fma_peak_flops_per_iter())
    lanes = per_iter // 2  # one FMA per lane of each chain per iteration
    assert lanes % 16 == 0 and lanes // 16 in (3, 6, 16), lanes
    out = ctypes.c_float()
    ticks = lib.fma_peak(200, ctypes.byref(out))
    assert out.value == 2.0 * lanes
    assert (ticks > 0) == (platform.machine() == "x86_64")
    for threads in (1, 2):
        run = pb.fma_slice(seconds=0.01, threads=threads)
        assert run.flops == run.flops_per_thread_call * threads and run.flops % per_iter == 0
        assert run().wall > 0


@needs_kernels
def test_the_loaded_build_follows_this_cpus_flags() -> None:
    """-march=native: AVX-512 where the CPU has it, else AVX2's path, with the tiles each path was tuned for."""
    info = ckernels.build_info()
    simd = set(info["cpu_simd"])
    expect = "avx512" if "avx512f" in simd else "avx2" if "avx2" in simd else info["path"]
    if any(f.startswith("-mno-avx512") for f in info["flags"]):
        assert info["path"] != "avx512"
    else:
        assert info["path"] == expect, info
    tiles = {"avx512": (12, 6, 2, 12, 16, 2**20), "avx2": (6, 4, 1, 2, 8, 128), "avx": (6, 4, 1, 2, 8, 128)}.get(
        info["path"], (2, 2, 2, 2, 16, 2**20))
    got = (info["mr"], info["mr_gru"], info["dense_nv"], info["mr_pair"], info["gru_units"], info["gru_kc"])
    assert got == tiles, info


@pytest.mark.skipif(platform.machine() != "x86_64" or ckernels.compiler() is None, reason="x86 -march targets")
@pytest.mark.parametrize("march, path", [
    ("sapphirerapids", "avx512 MR=12 MR_GRU=6 DENSE_NV=2 MR_PAIR=12 GRU_UNITS=16 GRU_KC=1048576 MR_LOOP=8"),
    ("icelake-server", "avx512 MR=12 MR_GRU=6 DENSE_NV=2 MR_PAIR=12 GRU_UNITS=16 GRU_KC=1048576 MR_LOOP=8"),
    ("znver3", "avx2 MR=6 MR_GRU=4 DENSE_NV=1 MR_PAIR=2 GRU_UNITS=8 GRU_KC=128 MR_LOOP=6"),
    ("x86-64", "portable-16-byte MR=2 MR_GRU=2 DENSE_NV=2 MR_PAIR=2 GRU_UNITS=16 GRU_KC=1048576 MR_LOOP=2"),
])
def test_the_build_for_each_cpu_kind_picks_its_path(march: str, path: str, tmp_path) -> None:  # noqa: ANN001
    """Compiled (not run) for other CPUs: the path follows the target's flags, so no CPU gets a path it lacks."""
    flags = [f for f in ckernels.FLAGS if f != "-march=native"]
    so = tmp_path / f"{march}.so"
    # -O0 last: the path is chosen by the preprocessor, and an unoptimized compile takes a fraction of the time.
    done = subprocess.run([ckernels.compiler(), *flags, f"-march={march}", "-O0", "-o", str(so), str(ckernels.SOURCE)],
                          capture_output=True, text=True, timeout=HANG_S)  # fmt: skip
    assert done.returncode == 0, done.stderr[-1000:]
    assert path.encode() + b"\0" in so.read_bytes(), f"{march}: the build does not name {path!r}"


@needs_kernels
@pytest.mark.skipif(platform.machine() != "x86_64", reason="the profile build reads the x86 time-stamp counter")
def test_kernel_ab_times_two_builds_and_profiles_the_stages(tmp_path) -> None:
    """The developers' A/B tool (benchmarks/kernel_ab.py): same source twice -> same rewards, a stage profile."""
    src, tool = ROOT / "world_model" / "learned" / "kernels.c", str(ROOT / "benchmarks" / "kernel_ab.py")
    changed = tmp_path / "changed.c"  # exp's leading coefficient nudged (AVX-512's and the portable one's)
    changed.write_text(src.read_text().replace("1.383683062158525e-3f", "1.6e-3f", 1).replace("1.9875691500e-4f",
                                                                                             "2.5e-4f", 1))
    args = ["--rounds", "1", "--population", "8", "--horizon", "2", "--profile", src, src, changed]
    run = subprocess.run([sys.executable, tool, *map(str, args)], capture_output=True, text=True, timeout=HANG_S)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.splitlines()
    diffs = [float(line.rsplit(" ", 1)[1]) for line in lines if "max |reward - first's|" in line]
    assert len(diffs) == 3 and diffs[0] == diffs[1] == 0.0 and diffs[2] > 0.0, run.stdout
    header = next(i for i, line in enumerate(lines) if "gru_input" in line)
    cycles = [float(x) for x in lines[header + 1].split()[1:]]
    assert len(cycles) == 4 + 3 + 1 and all(c > 0 for c in cycles), lines[header + 1]  # 3 head layers, their sum
    bad = subprocess.run([sys.executable, tool, "no-such-rev"], capture_output=True, text=True, timeout=HANG_S)
    assert bad.returncode == 1 and "neither a file nor a git revision" in bad.stderr and "Traceback" not in bad.stderr


def test_a_reward_head_too_deep_for_the_c_path_runs_eager() -> None:
    torch.manual_seed(0)
    model = RSSM("proprio", (3,), A, deter=24, stoch=6, hidden=20, layers=ckernels.MAX_HEAD, embed=8).eval()
    start, actions = belief(model, 3), torch.zeros(3, H, A)
    got, _ = fast.imagine_rewards(fast.fused_weights(model), start, actions, None)  # kernels=None: eager
    torch.testing.assert_close(got, model.reward(model.imagine(start, actions, sample=False)), rtol=1e-5, atol=1e-5)
    with pytest.raises(RuntimeError, match="reward head of at most 8 layers"):
        fast.imagine_rewards(fast.fused_weights(model), start, actions, None, kernels=True)


def test_c_kernels_can_be_turned_off(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("LATENT_MPC_KERNELS", "0")
    monkeypatch.setattr(ckernels, "_state", {})
    assert ckernels.load() is None and ckernels.why_not() == "disabled by LATENT_MPC_KERNELS=0"
    assert capsys.readouterr().err == ""  # off on purpose: silent
    with pytest.raises(RuntimeError, match="C kernels are not available: disabled"):
        fast.imagine_rewards(fast.fused_weights(small_model()), belief(small_model(), 2), torch.zeros(2, H, A), None,
                             kernels=True)  # fmt: skip


def test_a_failing_compiler_falls_back_to_eager(monkeypatch: pytest.MonkeyPatch, tmp_path, capsys) -> None:
    monkeypatch.setenv("CC", "/bin/false")
    monkeypatch.setenv("LATENT_MPC_CACHE", str(tmp_path))  # nothing cached: it must build
    monkeypatch.setattr(ckernels, "_state", {})
    if ckernels.load() is not None:
        pytest.skip("platform without the kernels build")
    assert ckernels.why_not().startswith("build failed: /bin/false failed"), ckernels.why_not()
    ckernels.load()  # asked again: the answer is cached and said once
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "C kernels are unavailable (build failed: /bin/false failed" in err, err
    assert ckernels.EAGER_SLOWDOWN in err
    assert list(tmp_path.iterdir()) == []  # no half-written library left behind
    model = small_model()
    start, actions = belief(model, 3), torch.zeros(3, H, A)
    got, _ = fast.imagine_rewards(fast.fused_weights(model), start, actions, None)  # kernels=None: eager
    torch.testing.assert_close(got, model.reward(model.imagine(start, actions, sample=False)), rtol=1e-5, atol=1e-5)


@needs_kernels
def test_the_update_benchmark_counts_an_updates_flops_and_pairs_it_with_both_peaks(tiny_dataset, tmp_path) -> None:  # noqa: ANN001
    out = tmp_path / "update.json"
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "update_bench.py"), "--data", str(tiny_dataset),
                           "--preset", "tiny", "--pairs", "2", "--json", str(out)], capture_output=True, text=True,
                          timeout=HANG_S, cwd=ROOT)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    import json

    r = json.loads(out.read_text())
    assert r["flops_per_update"] == sum(r["flops_by_op"].values()) > 0
    assert {"aten.mm", "aten.addmm"} & set(r["flops_by_op"]), r["flops_by_op"]
    assert r["fraction_of_fma_peak_spread"]["pairs"] == r["fraction_of_sgemm_peak_spread"]["pairs"] == 2
    assert r["fraction_of_fma_peak"] > 0 and r["fraction_of_sgemm_peak"] > 0
