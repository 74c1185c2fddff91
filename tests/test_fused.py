"""--fused on (TrainConfig.fused): the observe loop with a hand-written backward gives observe's values and
autograd's gradients up to rounding, draws the same noise, learns the same update, and is kept with the run."""

from __future__ import annotations

import dataclasses
import platform
from pathlib import Path

import pytest
import torch
from conftest import one_line_error, run_script, train_flag_is_kept
from toy_batches import toy_batch

from world_model.learned import ckernels
from world_model.learned.fast import blocks16, fuse, fused_weights
from world_model.learned.fused import _pack, fused_observe, loop_kernels
from world_model.learned.rssm import RSSM, LatentState, RSSMConfig
from world_model.learned.training import TrainConfig, make_adam, train_step

SMALL = RSSMConfig(deter=16, stoch=4, hidden=12, layers=1, embed=10, value=True)
CONFIG = TrainConfig(batch=4, length=8, free_nats_mode="mean", value_expectile=0.7)


def batch(seed: int) -> dict[str, torch.Tensor]:
    return toy_batch(seed, length=8, action_dim=2)


def model() -> RSSM:
    torch.manual_seed(0)
    m = RSSM.from_config(SMALL, "proprio", (5,), 2)
    for p in m.parameters():  # larger weights than the initialization's: both signs of every ELU and saturated gates
        p.data.mul_(2.0)
    return m


#: The fused loop's two implementations: kernels.c's (where its AVX-512 or AVX2 build loads) and torch ops.
LOOPS = [pytest.param("c", marks=pytest.mark.skipif(loop_kernels(torch.device("cpu"), torch.float32) is None,
                                                    reason="no AVX-512 or AVX2 build of kernels.c here")),
         "torch"]  # fmt: skip


def outputs_and_grads(m: RSSM, loop: str | None, noise: torch.Tensor | None, state: LatentState | None,
                      read: tuple[int, ...], b: dict[str, torch.Tensor] | None = None,
                      ) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:  # fmt: skip
    """Outputs and gradients of eager observe (``loop`` None) or the fused loop (``"c"`` or ``"torch"``)."""
    b = batch(0) if b is None else b
    m.zero_grad()
    init = None if state is None else LatentState(state.deter.clone().requires_grad_(),
                                                  state.stoch.clone().requires_grad_())  # fmt: skip
    embed = m.encoder(m.preprocess(b["obs"]))
    out = (fused_observe(m, embed, b["action"], noise, init, kernels=loop == "c") if loop is not None
           else m.observe(embed, b["action"], init, embedded=True, noise=noise, sample=noise is not None))  # fmt: skip
    got = [out.states.deter, out.states.stoch, out.posterior.mean, out.posterior.std, out.prior.mean, out.prior.std,
           out.last.deter, out.last.stoch]  # fmt: skip
    g = torch.Generator().manual_seed(5)
    loss = sum((got[i] * torch.randn(got[i].shape, generator=g)).sum() for i in read)
    loss.backward()
    grads = {k: p.grad.clone() for k, p in m.named_parameters() if p.grad is not None}
    if init is not None:
        grads |= {"init.deter": init.deter.grad.clone(), "init.stoch": init.stoch.grad.clone()}
    return got, grads


@pytest.mark.parametrize("loop", LOOPS)
@pytest.mark.parametrize("case", ["sampled", "mean", "from a state", "some outputs read"])
def test_values_and_gradients_are_observes(case: str, loop: str) -> None:
    m = model()
    noise = None if case == "mean" else m.observe_noise(batch(0)["action"], generator=torch.Generator().manual_seed(2))
    state = None
    if case == "from a state":
        g = torch.Generator().manual_seed(4)
        state = LatentState(torch.randn(4, 16, generator=g), torch.randn(4, 4, generator=g))
    read = (1, 4) if case == "some outputs read" else tuple(range(8))
    (want, want_grads), (got, got_grads) = (outputs_and_grads(m, f, noise, state, read) for f in (None, loop))
    for i, (a, b) in enumerate(zip(want, got, strict=True)):
        assert a.shape == b.shape and torch.allclose(a, b, rtol=1e-5, atol=1e-6), i
    assert set(want_grads) == set(got_grads)
    for k, a in want_grads.items():
        assert torch.allclose(a, got_grads[k], rtol=1e-4, atol=1e-5), (k, (a - got_grads[k]).abs().max())
    assert any(a.abs().max() > 0 for a in want_grads.values())


def ragged(rows: int) -> tuple[RSSM, dict[str, torch.Tensor], torch.Tensor, LatentState]:
    """A model and batch of ``rows`` rows whose sizes leave a tail in every tile: 3·40 gate columns (seven
    16-column blocks and 8 more), a hidden width of 33, 5 stochastic units."""
    torch.manual_seed(3)
    m = RSSM.from_config(RSSMConfig(deter=40, stoch=5, hidden=33, layers=1, embed=9), "proprio", (5,), 3)
    g = torch.Generator().manual_seed(6)
    b = {"obs": torch.randn(rows, 6, 5, generator=g), "action": torch.rand(rows, 6, 3, generator=g) * 2 - 1}
    noise = m.observe_noise(b["action"], generator=torch.Generator().manual_seed(2))
    return m, b, noise, LatentState(torch.randn(rows, 40, generator=g), torch.randn(rows, 5, generator=g))


@pytest.mark.parametrize("loop", LOOPS)
@pytest.mark.parametrize("rows", [11, 16, 13])
def test_sizes_that_leave_partial_tiles(loop: str, rows: int) -> None:
    """Row counts that split into unequal micro-tiles (16: 8 + 8 with AVX-512, 6 + 5 + 5 with AVX2), with every
    column tail, against eager observe."""
    m, b, noise, state = ragged(rows)
    (want, want_grads), (got, got_grads) = (outputs_and_grads(m, f, noise, state, tuple(range(8)), b)
                                            for f in (None, loop))  # fmt: skip
    for i, (a, c) in enumerate(zip(want, got, strict=True)):
        assert torch.allclose(a, c, rtol=1e-5, atol=1e-6), i
    for k, a in want_grads.items():
        assert torch.allclose(a, got_grads[k], rtol=1e-4, atol=1e-5), (k, (a - got_grads[k]).abs().max())


@pytest.mark.skipif(loop_kernels(torch.device("cpu"), torch.float32) is None, reason="no C loop here")
def test_the_c_loop_gives_the_same_bits_whatever_its_tiles_and_vector_width(monkeypatch: pytest.MonkeyPatch,
                                                                            tmp_path: Path) -> None:  # fmt: skip
    """Each sum runs in k order, so neither the rows per micro-tile nor the vector width changes a bit: the AVX2
    build (``-mno-avx512f`` on an AVX-512 CPU) and a 3-row tiling give this build's values and gradients exactly.
    (Torch's own matmuls around the loop may still round differently on another CPU.)"""
    m, b, noise, state = ragged(16)
    want, want_grads = outputs_and_grads(m, "c", noise, state, tuple(range(8)), b)
    for i, flags in enumerate(("-DMR_LOOP=3", "-mno-avx512f" if platform.machine() == "x86_64" else "-DMR_LOOP=1")):
        monkeypatch.setenv("LATENT_MPC_CFLAGS", flags)
        monkeypatch.setenv("LATENT_MPC_CACHE", str(tmp_path / str(i)))
        monkeypatch.setattr(ckernels, "_state", {})
        assert loop_kernels(torch.device("cpu"), torch.float32) is not None, (flags, ckernels.why_not())
        got, got_grads = outputs_and_grads(m, "c", noise, state, tuple(range(8)), b)
        assert all(torch.equal(a, c) for a, c in zip(want, got, strict=True)), flags
        assert all(torch.equal(a, got_grads[k]) for k, a in want_grads.items()), flags


@pytest.mark.skipif(loop_kernels(torch.device("cpu"), torch.float32) is None, reason="no C loop here")
@pytest.mark.parametrize("shape", [(200, 600), (30, 200), (5, 16), (7, 33), (3, 1)])
def test_the_loops_packing_is_blocks16s(shape: tuple[int, int]) -> None:
    """kernels.c's pack16, from a weight, its transpose and a column slice (views the update packs)."""
    lib = loop_kernels(torch.device("cpu"), torch.float32)
    w = torch.randn(shape[0], shape[1] + 3)
    for view in (w[:, 2 : 2 + shape[1]], w.t()[1 : 1 + shape[1]].t(), w[:, : shape[1]].t()):
        assert torch.equal(_pack(lib, view), blocks16(view)), (shape, view.stride())


def test_a_fused_update_learns_what_the_eager_one_does() -> None:
    """Five updates each way from the same weights and generator: the losses and weights agree to rounding, and the
    generator ends in the same state (the same random numbers were drawn)."""
    runs = []
    for fused in (False, True):
        torch.manual_seed(0)
        m = RSSM.from_config(SMALL, "proprio", (5,), 2)
        config = dataclasses.replace(CONFIG, fused=fused)
        opt, g = make_adam(m, config), torch.Generator().manual_seed(1)
        losses = [train_step(m, opt, batch(i), config, g)[0]["loss"] for i in range(5)]
        runs.append((losses, m.state_dict(), g.get_state()))
    (eager, w_eager, g_eager), (fused, w_fused, g_fused) = runs
    assert eager == pytest.approx(fused, rel=1e-4), (eager, fused)
    for k in w_eager:
        assert torch.allclose(w_eager[k], w_fused[k], rtol=1e-3, atol=1e-5), k
    assert torch.equal(g_eager, g_fused)
    with pytest.raises(ValueError, match="compile and fused are two ways"):
        train_step(m, opt, batch(0), dataclasses.replace(CONFIG, fused=True, compile=True), g)


def test_the_planner_plans_with_the_weights_of_the_last_fused_update() -> None:
    """Torch's fused Adam writes the parameters without bumping their version counters, which key the planner's
    cache of rearranged weights: after every update the cached weights must be the model's, not the first ones."""
    m = model()
    config = dataclasses.replace(CONFIG, fused=True)
    opt, g = make_adam(m, config), torch.Generator().manual_seed(1)
    first = fused_weights(m)
    for i in range(3):
        train_step(m, opt, batch(i), config, g)
        cached, fresh = fused_weights(m), fuse(m)
        assert cached is not first and torch.equal(cached.w_h, fresh.w_h), f"update {i}: stale planner weights"
        assert not torch.equal(cached.w_h, first.w_h)


def test_the_flag_trains_is_kept_with_the_run_and_refuses_compile(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "bad"
    bad = run_script("train_model", "--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off",
                     "--steps", 2, "--fused", "on", "--compile", "on")  # fmt: skip
    assert "--compile on and --fused on are two ways" in one_line_error(bad, 2, "train_model")
    assert not out.exists()
    train_flag_is_kept(tiny_dataset, tmp_path, ["--fused", "on"], "fused")
