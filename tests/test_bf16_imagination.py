"""kernels.c's ``rssm_imagine_bf16``: the imagination with its matmuls in bfloat16 (``imagine_rewards(bf16=True)``)."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from conftest import one_line_error, run_script

from world_model.learned import ckernels
from world_model.learned.checkpoint import read_checkpoint
from world_model.learned.fast import FusedRSSM, draw_noise, fused_weights, imagine_rewards
from world_model.learned.rssm import RSSM, LatentState, RSSMConfig

LIB = ckernels.load()
BUILT = LIB is not None and bool(LIB.rssm_has_bf16())
needs_bf16 = pytest.mark.skipif(not BUILT, reason="the C kernels are not built for AVX512_BF16 here")


def bf(x: torch.Tensor) -> torch.Tensor:
    """x rounded to bfloat16 (nearest even), back in float32: what the kernel feeds its dot products."""
    return x.to(torch.bfloat16).float()


def reference(f: FusedRSSM, h: torch.Tensor, z: torch.Tensor, actions: torch.Tensor,
              noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """The same imagination in torch, each matmul's inputs and weights rounded to bfloat16 and summed in float32
    (a product of two bfloat16 values is exact in float32), so only the order of the sums and the activations'
    approximations tell it from the kernel."""
    D, S, _, _ = f.sizes
    rewards, hs, zs = [], [], []
    for t in range(actions.shape[1]):
        x = F.elu(bf(z) @ bf(f.w_in_z) + bf(actions[:, t]) @ bf(f.w_in_a) + f.b_in)
        gi = bf(x) @ bf(f.w_ih) + f.b_ih
        gh = bf(h) @ bf(f.w_h[:, : 3 * D]) + f.b_h[: 3 * D]
        r = torch.sigmoid(gi[:, :D] + gh[:, :D])
        u = torch.sigmoid(gi[:, D : 2 * D] + gh[:, D : 2 * D])
        n = torch.tanh(gi[:, 2 * D :] + r * gh[:, 2 * D :])
        h = (1 - u) * n + u * h
        p = F.elu(bf(h) @ bf(f.w_h[:, 3 * D :]) + f.b_h[3 * D :])
        mean, raw = (bf(p) @ bf(f.w_prior) + f.b_prior).split(S, -1)
        z = mean + (F.softplus(raw) + f.min_std) * noise[t]
        rewards.append(head(f.reward, h, z)), hs.append(h), zs.append(z)
    return torch.stack(rewards, 1), torch.stack(hs, 1), torch.stack(zs, 1)


def head(layers: tuple[tuple[torch.Tensor, torch.Tensor], ...], h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """A head on [h, z] as the kernel computes it: bfloat16 inputs, the 1-wide last layer in float32."""
    y = torch.cat([h, z], -1)
    for i, (w, b) in enumerate(layers):
        last = i == len(layers) - 1
        y = (y @ w if last and i > 0 else bf(y) @ bf(w)) + b
        y = y if last else F.elu(y)
    return y[:, 0]


def setup(action_dim: int, rows: int, horizon: int = 4, config: RSSMConfig | None = None, seed: int = 0):
    torch.manual_seed(seed)
    model = RSSM.from_config(config or RSSMConfig(value=True), "proprio", (24,), action_dim).eval()
    f = fused_weights(model)
    g = torch.Generator().manual_seed(seed)
    start = LatentState(torch.randn(rows, model.deter_size, generator=g).tanh(),
                        torch.randn(rows, model.stoch_size, generator=g))  # fmt: skip
    actions = torch.rand(rows, horizon, action_dim, generator=g) * 2 - 1
    noise = draw_noise(rows, horizon, model.stoch_size, True, g, actions.device, None)
    return f, start, actions, noise


def close_step_by_step(f: FusedRSSM, start: LatentState, actions: torch.Tensor, noise: torch.Tensor,
                       rewards: torch.Tensor, states: LatentState) -> None:  # fmt: skip
    """Each step of the kernel's imagination against the reference's step from the kernel's own previous state:
    a sum order that differs in the last bit can round a bfloat16 input the other way (one bfloat16 ulp, 2^-8),
    which a whole rollout would carry on and grow, so steps are compared one at a time, each to such flips, and
    nearly all of each step's values to float32 rounding. A wrong pairing of k would be off by the values' size."""
    h, z = start.deter, start.stoch
    for t in range(actions.shape[1]):
        want_r, want_h, want_z = reference(f, h, z, actions[:, t : t + 1], noise[t : t + 1])
        for got, want in ((states.deter[:, t], want_h[:, 0]), (states.stoch[:, t], want_z[:, 0])):
            torch.testing.assert_close(got, want, atol=2e-3, rtol=1e-3)
            assert ((got - want).abs() < 2e-5).float().mean() > 0.95, "flips are rare: the rest agree to rounding"
        torch.testing.assert_close(rewards[:, t], want_r[:, 0], atol=5e-4, rtol=1e-3)
        h, z = states.deter[:, t], states.stoch[:, t]


@needs_bf16
@pytest.mark.parametrize(("action_dim", "rows"), [(6, 100), (1, 37), (2, 4), (6, 260)])
def test_the_kernel_computes_the_bf16_rounded_imagination(action_dim: int, rows: int) -> None:
    f, start, actions, noise = setup(action_dim, rows)
    rewards, states = imagine_rewards(f, start, actions, noise, keep_states=True, bf16=True)
    assert states is not None
    close_step_by_step(f, start, actions, noise, rewards, states)
    alone, _ = imagine_rewards(f, start, actions, noise, bf16=True)
    assert torch.equal(alone, rewards), "keeping the states does not change the rewards"
    values = torch.empty(rows)
    with_values, _ = imagine_rewards(f, start, actions, noise, bf16=True, values=values)
    assert torch.equal(with_values, rewards), "the value head in the same call does not change the rewards"
    want = head(f.value, states.deter[:, -1], states.stoch[:, -1])
    torch.testing.assert_close(values, want, atol=5e-4, rtol=1e-3)
    assert ((values - want).abs() < 2e-5).float().mean() > 0.95


@needs_bf16
def test_the_evaluator_takes_the_kernels_value_and_scores_as_float32_up_to_rounding() -> None:
    from world_model.learned.evaluators import LatentEvaluator

    torch.manual_seed(0)
    model = RSSM.from_config(RSSMConfig(value=True), "proprio", (24,), 2).eval()
    belief = LatentState(torch.randn(1, model.deter_size).tanh(), torch.randn(1, model.stoch_size))
    candidates = torch.rand(100, 4, 2) * 2 - 1
    fp32 = LatentEvaluator(model, belief, 4, seed=3).evaluate(candidates)
    got = LatentEvaluator(model, belief, 4, seed=3, bf16=True).rollout(candidates, decode=False)
    no_value = LatentEvaluator(model, belief, 4, seed=3, bf16=True, value=False).evaluate(candidates)
    assert not torch.equal(got.returns, fp32)
    assert (got.returns - fp32).abs().max() < 0.02 * fp32.abs().max() + 1e-3
    # the evaluator's own draw (seed 3): its imagination's last states, and V there in float32
    noise = draw_noise(100, 4, model.stoch_size, True, torch.Generator().manual_seed(3), candidates.device, None)
    start = LatentState(*(x.expand(100, -1) for x in belief))
    rewards, states = imagine_rewards(fused_weights(model), start, candidates, noise, keep_states=True, bf16=True)
    assert states is not None
    torch.testing.assert_close(no_value, rewards.sum(-1))
    v = got.returns - no_value  # the same imagination with and without V: the kernel's V at the last states
    with torch.no_grad():
        want = model.terminal_value(LatentState(states.deter[:, -1], states.stoch[:, -1]))
    assert (v - want).abs().max() < 0.02 * want.abs().max() + 1e-4, "V at each candidate's own last state"
    with pytest.raises(ValueError, match="fast path"):
        LatentEvaluator(model, belief, 4, fast=False, bf16=True)


@needs_bf16
def test_it_differs_from_the_float32_kernel_by_bf16_rounding_only() -> None:
    f, start, actions, noise = setup(6, 100)
    r16, s16 = imagine_rewards(f, start, actions, noise, keep_states=True, bf16=True)
    r32, s32 = imagine_rewards(f, start, actions, noise, keep_states=True)
    assert s16 is not None and s32 is not None
    assert not torch.equal(r16, r32), "bfloat16 inputs round differently"
    assert (r16 - r32).abs().max() < 0.02 * r32.abs().max()
    assert (s16.deter - s32.deter).abs().max() < 0.02


@needs_bf16
def test_a_planet_sized_head_and_a_nan_start_row() -> None:
    config = RSSMConfig(deter=64, stoch=10, hidden=48, layers=3, embed=32)  # 3 reward layers: a middle one too
    f, start, actions, noise = setup(3, 12, horizon=3, config=config)
    rewards, states = imagine_rewards(f, start, actions, noise, keep_states=True, bf16=True)
    assert states is not None
    close_step_by_step(f, start, actions, noise, rewards, states)
    start.deter[5, 7] = float("nan")
    with_nan, _ = imagine_rewards(f, start, actions, noise, bf16=True)
    assert torch.isnan(with_nan[5]).all(), "a NaN in a row's start makes its rewards NaN (the MPC's check relies on it)"
    ok = torch.arange(12) != 5
    assert torch.equal(with_nan[ok], rewards[ok]), "rows are independent"


def test_it_is_refused_without_the_kernels() -> None:
    f, start, actions, noise = setup(2, 4)
    with pytest.raises(ValueError, match="runs in the C kernels"):
        imagine_rewards(f, start, actions, noise, kernels=False, bf16=True)
    if not BUILT:
        with pytest.raises(RuntimeError, match="AVX512_BF16"):
            imagine_rewards(f, start, actions, noise, bf16=True)


ARGS = ["--task", "cartpole-swingup", "--episode-steps", 160, "--seed-episodes", 2, "--updates-per-episode", 4,
        "--eval-every", 480, "--preset", "tiny", "--value", "on", "--rerun", "off", "--threads", 1]  # fmt: skip


def curve_rows(run: Path) -> list[dict[str, str]]:
    with open(run / "curve.csv", newline="") as fh:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(fh)]


@needs_bf16
def test_the_loop_plans_in_bf16_keeps_it_with_the_run_and_run_mpc_plans_as_it_did(tmp_path: Path) -> None:
    on, off = tmp_path / "on", tmp_path / "off"
    for out, flag in ((on, "on"), (off, "off")):
        r = run_script("train_agent", *ARGS, "--env-steps", 640, "--plan-bf16", flag, "--out", out)
        assert r.returncode == 0, r.stderr[-2000:]
    assert read_checkpoint(on / "latest.pt")["extra"]["plan_bf16"] is True
    assert "plan_bf16" not in read_checkpoint(off / "latest.pt")["extra"], "a float32 run's checkpoint is as before"
    got, base = curve_rows(on), curve_rows(off)
    assert [r["env_steps"] for r in got] == [r["env_steps"] for r in base]
    assert got != base, "bfloat16 imagination plans other actions"
    assert "differs from the run" in one_line_error(
        run_script("train_agent", *ARGS, "--env-steps", 800, "--plan-bf16", "off", "--out", on, "--resume"), 2)
    resumed = run_script("train_agent", *ARGS, "--env-steps", 800, "--out", on, "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert read_checkpoint(on / "latest.pt")["extra"]["plan_bf16"] is True, "a resumed run keeps its precision"
    for flags, want in (((), True), (("--plan-bf16", "off"), False)):
        ev = tmp_path / f"eval-{want}"
        r = run_script("run_mpc", "--model", on, "--episodes", 1, "--rerun", "off", "--threads", 1, "--out", ev, *flags)
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads((ev / "results.json").read_text())["settings"]["bf16"] is want


def test_plan_bf16_without_the_kernels_is_one_line(tmp_path: Path) -> None:
    r = run_script("train_agent", *ARGS, "--env-steps", 640, "--plan-bf16", "on", "--out", tmp_path / "x",
                   env={**os.environ, "LATENT_MPC_KERNELS": "0"})  # fmt: skip
    assert "--plan-bf16 on runs in the C kernels" in one_line_error(r, 2)
    assert not (tmp_path / "x").exists(), "nothing is created"
    sim = run_script("run_mpc", "--task", "cartpole-swingup", "--model", "sim", "--plan-bf16", "on", "--episodes", 1,
                     "--rerun", "off", "--out", tmp_path / "s")  # fmt: skip
    assert "applies to a trained model only" in one_line_error(sim, 2)
