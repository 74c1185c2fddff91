"""--bf16 on (TrainConfig.bf16): the fused update with the world model's batched matmuls in bfloat16 gives the float32
update's losses and gradients to bfloat16's rounding, leaves the float32 update as it was, is kept with the run, and
is refused where it cannot run as asked."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from conftest import HANG_S, one_line_error, run_script, train_flag_is_kept
from test_fused import CONFIG, batch, model

from world_model.cli import UsageError, check_bf16
from world_model.learned import ckernels
from world_model.learned.training import elbo, make_adam, train_step

NATIVE = "avx512_bf16" in ckernels.simd_flags()
needs_native = pytest.mark.skipif(not NATIVE, reason="the CPU has no AVX512_BF16")


def losses_and_grads(bf16: bool) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    m = model()
    b = batch(0)
    config = dataclasses.replace(CONFIG, fused=True, bf16=bf16)
    loss, parts = elbo(m, b["obs"], b["action"], b["reward"], config, torch.Generator().manual_seed(3))
    loss.backward()
    return ({k: v.item() for k, v in parts.items()},
            {k: p.grad.clone() for k, p in m.named_parameters() if p.grad is not None})  # fmt: skip


def test_losses_and_gradients_are_the_float32_updates_to_bf16_rounding() -> None:
    want, want_grads = losses_and_grads(False)
    got, got_grads = losses_and_grads(True)
    assert got.keys() == want.keys() and got_grads.keys() == want_grads.keys()
    for k, v in want.items():  # bfloat16 keeps 8 bits of mantissa: a relative 2^-8 per product, sums in float32
        assert got[k] == pytest.approx(v, rel=2e-2, abs=1e-3), (k, got[k], v)
    for k, g in want_grads.items():
        err = ((got_grads[k] - g).norm() / g.norm().clamp_min(1e-6)).item()
        assert err < 0.05, (k, err)
    assert got != want, "bf16 changed nothing: the matmuls did not run in bfloat16"


def test_updates_learn_as_the_float32_ones_and_draw_the_same_noise() -> None:
    runs = []
    for bf16 in (False, True):
        m = model()
        config = dataclasses.replace(CONFIG, fused=True, bf16=bf16)
        opt, g = make_adam(m, config), torch.Generator().manual_seed(1)
        losses = [train_step(m, opt, batch(i % 2), config, g)[0]["loss"] for i in range(20)]
        runs.append((losses, g.get_state()))
    (f32, g32), (b16, g16) = runs
    assert b16[-1] < 0.9 * b16[0], f"bf16 updates did not lower the loss: {b16[0]:.3f} -> {b16[-1]:.3f}"
    assert b16 == pytest.approx(f32, rel=5e-2), (f32, b16)
    assert torch.equal(g32, g16)


def test_needs_the_fused_update() -> None:
    m = model()
    b = batch(0)
    with pytest.raises(ValueError, match="bf16 runs in the fused update"):
        elbo(m, b["obs"], b["action"], b["reward"], dataclasses.replace(CONFIG, bf16=True))
    with pytest.raises(UsageError, match="--bf16 on runs in the fused update"):
        check_bf16(dataclasses.replace(CONFIG, bf16=True))


def test_refused_on_a_cpu_without_native_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ckernels, "simd_flags", lambda: ["avx2", "fma"])
    with pytest.raises(UsageError, match="--bf16 on needs a CPU with AVX512_BF16; this one has avx2 fma"):
        check_bf16(dataclasses.replace(CONFIG, fused=True, bf16=True))


@needs_native
def test_the_flag_is_kept_with_the_run(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "bad"
    bad = run_script("train_model", "--data", tiny_dataset, "--out", out, "--preset", "tiny", "--rerun", "off",
                     "--steps", 2, "--bf16", "on")  # fmt: skip
    assert "--bf16 on runs in the fused update: add --fused on" in one_line_error(bad, 2, "train_model")
    assert not out.exists()
    train_flag_is_kept(tiny_dataset, tmp_path, ["--fused", "on", "--bf16", "on"], "bf16")


@needs_native
@pytest.mark.skipif(ckernels.load() is None, reason="no C kernels here: the benchmark's FMA peak needs them")
def test_the_update_benchmark_times_it_against_eager(tiny_dataset: Path, tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    out = tmp_path / "update.json"
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "update_bench.py"), "--data", str(tiny_dataset),
                           "--preset", "tiny", "--pairs", "2", "--bf16", "--json", str(out)], capture_output=True,
                          text=True, cwd=root, timeout=HANG_S)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["bf16"] and r["fused"] and r["versus_preset"]["time_ratio"] > 0
    assert r["versus_preset"]["time_ratio_spread"]["pairs"] == 2
