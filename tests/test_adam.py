"""FusedAdam steps bit for bit as torch.optim.Adam(fused=True), shares its state_dict, and spares the process
torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import torch

from world_model.learned.adam import FusedAdam


def _params(seed: int) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(*s, generator=g)) for s in ((7, 5), (5,), (33,), (3, 4))]


def _grads(params: list[torch.nn.Parameter], step: int) -> None:
    g = torch.Generator().manual_seed(100 + step)
    for i, p in enumerate(params):
        # The last parameter has no gradient on odd steps: both optimizers must skip it and keep its state.
        p.grad = None if (i == 3 and step % 2) else torch.randn(p.shape, generator=g)


def _groups(params: list[torch.nn.Parameter]) -> list[dict]:
    return [{"params": params[:3]}, {"params": params[3:], "lr": 3e-2}]


def _step_both(mine: FusedAdam, theirs: torch.optim.Adam, a: list, b: list, steps: range) -> None:
    for k in steps:
        _grads(a, k)
        _grads(b, k)
        mine.step()
        theirs.step()


def _assert_same(a: list, b: list, mine: FusedAdam, theirs: torch.optim.Adam) -> None:
    for p, q in zip(a, b, strict=True):
        assert torch.equal(p, q)
    sa, sb = mine.state_dict(), theirs.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    assert sorted(sa["state"]) == sorted(sb["state"])
    for i, s in sa["state"].items():
        for key, value in s.items():
            assert torch.equal(value, sb["state"][i][key]), (i, key)
            assert value.dtype == sb["state"][i][key].dtype, (i, key)


def test_steps_are_bit_identical_to_torch_fused_adam() -> None:
    a, b = _params(0), _params(0)
    mine = FusedAdam(_groups(a), lr=1e-3, eps=1e-4)
    theirs = torch.optim.Adam(_groups(b), lr=1e-3, eps=1e-4, fused=True)
    _step_both(mine, theirs, a, b, range(6))
    assert not torch.equal(a[0], _params(0)[0])  # it moved
    _assert_same(a, b, mine, theirs)


def test_state_dict_loads_both_ways_and_steps_on_identically() -> None:
    a, b = _params(1), _params(1)
    mine = FusedAdam(_groups(a), lr=1e-3, eps=1e-4)
    theirs = torch.optim.Adam(_groups(b), lr=1e-3, eps=1e-4, fused=True)
    _step_both(mine, theirs, a, b, range(3))
    # Swap: each optimizer continues from the other's state, on fresh parameters with the same values.
    a2 = [torch.nn.Parameter(p.detach().clone()) for p in a]
    b2 = [torch.nn.Parameter(p.detach().clone()) for p in b]
    mine2 = FusedAdam(_groups(a2), lr=0.5, eps=1e-4)  # the saved lr wins, as in torch
    mine2.load_state_dict(theirs.state_dict())
    theirs2 = torch.optim.Adam(_groups(b2), lr=1e-3, eps=1e-4, fused=True)
    theirs2.load_state_dict(mine.state_dict())
    assert mine2.param_groups[0]["lr"] == 1e-3 and mine2.param_groups[1]["lr"] == 3e-2
    _step_both(mine2, theirs2, a2, b2, range(3, 7))
    _assert_same(a2, b2, mine2, theirs2)
    before = {k: v.clone() for k, v in theirs.state_dict()["state"][0].items()}
    _grads(a2, 7)
    mine2.step()
    for k, v in theirs.state_dict()["state"][0].items():  # what FusedAdam loaded, it copied
        assert torch.equal(v, before[k]), k


def test_a_mismatched_state_dict_is_refused() -> None:
    a = _params(2)
    mine = FusedAdam(_groups(a), lr=1e-3)
    other = FusedAdam([{"params": a}], lr=1e-3)
    try:
        mine.load_state_dict(other.state_dict())
    except ValueError as e:
        assert "groups of sizes [4], this optimizer [3, 1]" in str(e)
    else:
        raise AssertionError("loaded a state_dict of other groups")


def test_a_step_bumps_the_version_of_each_stepped_parameter() -> None:
    a = _params(3)
    mine = FusedAdam(_groups(a), lr=1e-3)
    _grads(a, 1)  # the last parameter has no gradient
    before = [p._version for p in a]
    mine.step()
    assert [p._version > v for p, v in zip(a, before, strict=True)] == [True, True, True, False]
    mine.zero_grad(set_to_none=True)
    assert all(p.grad is None for p in a)


def test_a_fused_fit_never_imports_torch_dynamo() -> None:
    code = (
        "import sys, torch\n"
        "from world_model.learned.rssm import RSSM, RSSMConfig\n"
        "from world_model.learned.training import TrainConfig, make_adam, train_step\n"
        "model = RSSM.from_config(RSSMConfig(deter=16, stoch=4, hidden=12, layers=1, embed=10), 'proprio', (5,), 2)\n"
        "config = TrainConfig(batch=4, length=8, fused=True)\n"
        "opt = make_adam(model, config)\n"
        "g = torch.Generator().manual_seed(0)\n"
        "obs = torch.randn(4, 8, 5, generator=g)\n"
        "batch = {'obs': obs, 'action': torch.rand(4, 8, 2, generator=g) * 2 - 1, 'reward': obs[..., 0].sigmoid()}\n"
        "for _ in range(2):\n"
        "    train_step(model, opt, batch, config, g)\n"
        "assert 'torch._dynamo' not in sys.modules, 'torch._dynamo was imported'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
