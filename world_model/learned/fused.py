"""The RSSM's observe loop with a hand-written backward (``TrainConfig.fused``, ``--fused on``): the sequential part
of a training update in far fewer ops than autograd records.

Eagerly, each of the L steps records ~40 small ops whose backward autograd replays one by one, each weight's
gradient a [B]-row matmul per step. Here the forward runs without recording; the backward walks the steps back
computing only the gradients that must be sequential (the carried deterministic and stochastic state's), and every
weight's gradient is one matmul over all B·L rows at the end. The parts that do not feed the recurrence run batched
over all steps outside the loop: the prior (through autograd, on the returned deterministic states) and the
embedding's share of the posterior's first layer. The sums run in another order than autograd's, so results differ
from an eager run by rounding: a flag, kept with the run.

Where kernels.c's AVX-512 or AVX2 build loads, the whole loop, forward and backward, is one C call each
(``observe_forward`` / ``observe_backward``): no per-step op dispatch, and the [B]-row matmuls as register tiles
over packed weights. Each sum runs in k order, so both builds give the same bits. Elsewhere it runs as torch ops
(the same arithmetic, another rounding).
"""

from __future__ import annotations

import ctypes
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from world_model.learned import ckernels
from world_model.learned.rssm import RSSM, Gaussian, LatentState, Observed
from world_model.learned.training import low_precision


def supported(model: RSSM) -> str | None:
    """None when ``model``'s transition is the layout this loop implements, else why not."""
    pre, post = model.pre_gru, model.post_net
    if not (isinstance(pre[0], torch.nn.Linear) and isinstance(pre[1], torch.nn.ELU) and len(pre) == 2):
        return "pre_gru is not Linear -> ELU"
    if not (len(post) == 3 and isinstance(post[1], torch.nn.ELU) and post[1].alpha == 1.0):
        return "post_net is not Linear -> ELU -> Linear"
    if not isinstance(model.gru, torch.nn.GRUCell) or model.gru.bias is False:
        return "gru is not a GRUCell with biases"
    return None


def loop_kernels(device: torch.device, dtype: torch.dtype) -> ctypes.CDLL | None:
    """kernels.c's library where the C loop runs: float32 on the CPU, an AVX-512 or AVX2 build (the 16-byte
    portable build's tiles were never measured against torch's ops), else None."""
    if device.type != "cpu" or dtype != torch.float32:
        return None
    info = ckernels.build_info()
    return ckernels.load() if info is not None and info["path"] in ("avx512", "avx2") else None


def fused_observe(model: RSSM, embed: Tensor, actions: Tensor, noise: Tensor | None, state: LatentState | None = None,
                  kernels: bool | None = None, bf16: bool = False) -> Observed:  # fmt: skip
    """``model.observe(embed, actions, state, embedded=True, noise=noise)``, the same values up to rounding, with the
    hand-written backward: ``embed [B, L, E]``, ``actions [B, L, A]``, ``noise [L, B, S]`` (``observe_noise``; None
    filters with the posterior mean). ``kernels``: the loop in C (True: required), in torch ops (False), or in C
    where it loads (None). ``bf16``: the batched matmuls outside the recurrence (its inputs' shares, the prior,
    the weight gradients) in bfloat16 with float32 accumulation; the recurrence stays float32."""
    why = supported(model)
    assert why is None, f"fused_observe: {why}"
    B, L = actions.shape[:2]
    assert tuple(actions.shape) == (B, L, model.action_dim), (
        f"actions must be [B, L, {model.action_dim}], got {list(actions.shape)}"
    )
    assert embed.shape[:2] == (B, L), f"embed must be [{B}, {L}, E] like actions, got {list(embed.shape)}"
    if noise is not None:
        assert tuple(noise.shape) == (L, B, model.stoch_size), (
            f"noise must be [L, B, stoch] = [{L}, {B}, {model.stoch_size}], got {list(noise.shape)}"
        )
    state = model.initial_state(B, actions.device) if state is None else state
    D, S = model.deter_size, model.stoch_size
    first, pre = model.post_net[0], model.pre_gru[0]
    # What does not depend on the carried state, for all steps at once ([L, B, H]): the action's share of the
    # transition's first layer and the embedding's share of the posterior's.
    with low_precision(bf16, actions.device):
        a_part = F.linear(actions.transpose(0, 1), pre.weight[:, S:], pre.bias).float()
        e_part = F.linear(embed.transpose(0, 1), first.weight[:, D:], first.bias).float()
    zeros = torch.zeros(L, B, S, dtype=actions.dtype, device=actions.device)
    lib = None if kernels is False else loop_kernels(actions.device, actions.dtype)
    why_not = ckernels.why_not() or "neither AVX-512 nor AVX2"
    assert lib is not None or not kernels, f"fused_observe: no C loop here ({why_not})"
    deters, stochs, means, stds = _Loop.apply(
        lib, bf16, a_part, e_part, zeros if noise is None else noise, state.deter, state.stoch, model.min_std,
        pre.weight, model.gru.weight_ih, model.gru.bias_ih, model.gru.weight_hh, model.gru.bias_hh, first.weight,
        model.post_net[2].weight, model.post_net[2].bias,
    )  # fmt: skip
    with low_precision(bf16, actions.device):
        prior = model._gaussian(model.prior_net(deters).float())
    return Observed(states=LatentState(deters, stochs), posterior=Gaussian(means, stds), prior=prior,
                    last=LatentState(deters[:, -1], stochs[:, -1]))  # fmt: skip


_elu_backward = torch.ops.aten.elu_backward  # (grad, alpha, scale, input_scale, is_result, result): autograd's own
_sigmoid_backward = torch.ops.aten.sigmoid_backward.grad_input
_tanh_backward = torch.ops.aten.tanh_backward.grad_input


class _Loop(torch.autograd.Function):
    """The filtering recursion over time-major inputs into time-major buffers ``[L, B, *]`` (each step writes its
    rows in place, so nothing is stacked); returns batch-first views ``deters [B, L, D]``, ``stochs``, ``means``,
    ``stds [B, L, S]``."""

    @staticmethod
    def forward(ctx: Any, lib: ctypes.CDLL | None, bf16: bool, a_part: Tensor, e_part: Tensor, noise: Tensor,
                h0: Tensor, z0: Tensor, min_std: float, w1: Tensor, w_ih: Tensor, b_ih: Tensor, w_hh: Tensor,
                b_hh: Tensor, wq1: Tensor, wq2: Tensor,
                bq2: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
        L, B, S = noise.shape
        D = h0.shape[-1]
        H = a_part.shape[-1]
        w1z, wq1h = w1[:, :S].t(), wq1[:, :D].t()
        w_ih_t, w_hh_t, wq2_t = w_ih.t(), w_hh.t(), wq2.t()

        def buf(*shape: int) -> Tensor:
            return torch.empty(*shape, dtype=noise.dtype, device=noise.device)

        hs, zs = buf(L + 1, B, D), buf(L + 1, B, S)  # row 0: the state before the first step
        hs[0], zs[0] = h0, z0
        ctx.lib, ctx.min_std, ctx.bf16 = lib, min_std, bf16
        x, gh, rz, n, hmn, q, o, std = (buf(L, B, k) for k in (H, 3 * D, 2 * D, D, D, H, 2 * S, S))
        if lib is not None:
            keep = {"f_w1z": _pack(lib, w1z), "f_wih": _pack(lib, w_ih_t), "f_whh": _pack(lib, w_hh_t),
                    "f_wq1h": _pack(lib, wq1h), "f_wq2": _pack(lib, wq2_t), "b_ih": b_ih.contiguous(),
                    "b_hh": b_hh.contiguous(), "bq2": bq2.contiguous(), "a_part": a_part.contiguous(),
                    "e_part": e_part.contiguous(), "noise": noise.contiguous(), "hs": hs, "zs": zs, "x": x, "gh": gh,
                    "rz": rz, "n": n, "hmn": hmn, "q": q, "o": o, "std": std, "scratch": buf(B * 3 * D)}  # fmt: skip
            lib.observe_forward(ctypes.byref(_struct(keep, L, B, S, D, H, min_std, False)))
        else:
            x_pre, q_pre = buf(L, B, H), buf(L, B, H)
            for t in range(L):
                torch.addmm(a_part[t], zs[t], w1z, out=x_pre[t])
                x[t] = F.elu(x_pre[t])
                gi = torch.addmm(b_ih, x[t], w_ih_t)
                torch.addmm(b_hh, hs[t], w_hh_t, out=gh[t])
                torch.sigmoid(gi[:, : 2 * D] + gh[t, :, : 2 * D], out=rz[t])
                torch.tanh(torch.addcmul(gi[:, 2 * D :], rz[t, :, :D], gh[t, :, 2 * D :]), out=n[t])
                torch.sub(hs[t], n[t], out=hmn[t])
                torch.addcmul(n[t], rz[t, :, D:], hmn[t], out=hs[t + 1])
                torch.addmm(e_part[t], hs[t + 1], wq1h, out=q_pre[t])
                q[t] = F.elu(q_pre[t])
                torch.addmm(bq2, q[t], wq2_t, out=o[t])
                torch.add(F.softplus(o[t, :, S:]), min_std, out=std[t])
                torch.addcmul(o[t, :, :S], std[t], noise[t], out=zs[t + 1])
        ctx.save_for_backward(noise, w1, w_ih, w_hh, wq1, wq2, hs, zs, x, gh, rz, n, hmn, q, o)
        ctx.dims = (L, B, S, D)
        return hs[1:].transpose(0, 1), zs[1:].transpose(0, 1), o[:, :, :S].transpose(0, 1), std.transpose(0, 1)

    @staticmethod
    def backward(ctx: Any, d_h: Tensor | None, d_z: Tensor | None, d_m: Tensor | None,
                 d_s: Tensor | None) -> tuple[Tensor | None, ...]:  # fmt: skip
        noise, w1, w_ih, w_hh, wq1, wq2, hs, zs, x, gh, rz, n, hmn, q, o = ctx.saved_tensors
        L, B, S, D = ctx.dims
        H = x.shape[-1]
        w1z, wq1h = w1[:, :S], wq1[:, :D]

        def upstream(g: Tensor | None, width: int) -> Tensor:  # time-major; an output the loss ignores counts zero
            return noise.new_zeros(L, B, width) if g is None else g.transpose(0, 1)

        d_h, d_z, d_m, d_s = upstream(d_h, D), upstream(d_z, S), upstream(d_m, S), upstream(d_s, S)
        d_o, d_qpre, d_gi, d_gh, d_xpre = (noise.new_empty(L, B, k) for k in (2 * S, H, 3 * D, 3 * D, H))
        carry_h, carry_z = noise.new_zeros(B, D), noise.new_zeros(B, S)
        wants_state = ctx.needs_input_grad[4] or ctx.needs_input_grad[5]
        if ctx.lib is not None:
            lib = ctx.lib
            keep = {"b_wq2": _pack(lib, wq2), "b_wq1h": _pack(lib, wq1h), "b_wih": _pack(lib, w_ih),
                    "b_whh": _pack(lib, w_hh), "b_w1z": _pack(lib, w1z), "noise": noise.contiguous(), "x": x, "gh": gh,
                    "rz": rz, "n": n, "hmn": hmn, "q": q, "o": o, "d_h": d_h.contiguous(), "d_z": d_z.contiguous(),
                    "d_m": d_m.contiguous(), "d_s": d_s.contiguous(), "d_o": d_o, "d_qpre": d_qpre, "d_gi": d_gi,
                    "d_gh": d_gh, "d_xpre": d_xpre, "carry_h": carry_h, "carry_z": carry_z,
                    "scratch": noise.new_empty(B * max(3 * D, D + S))}  # fmt: skip
            ctx.lib.observe_backward(ctypes.byref(_struct(keep, L, B, S, D, H, ctx.min_std, wants_state)))
        else:
            for t in reversed(range(L)):
                dz = d_z[t] + carry_z
                torch.add(d_m[t], dz, out=d_o[t, :, :S])
                d_o[t, :, S:] = torch.ops.aten.softplus_backward(torch.addcmul(d_s[t], dz, noise[t]), o[t, :, S:], 1.0,
                                                                  20.0)  # fmt: skip
                d_qpre[t] = _elu_backward(d_o[t] @ wq2, 1.0, 1.0, 1.0, True, q[t])
                dh_new = torch.addmm(d_h[t] + carry_h, d_qpre[t], wq1h)
                r, zg = rz[t, :, :D], rz[t, :, D:]
                kept = dh_new * zg
                _tanh_backward(dh_new - kept, n[t], grad_input=d_gi[t, :, 2 * D :])
                _sigmoid_backward(d_gi[t, :, 2 * D :] * gh[t, :, 2 * D :], r, grad_input=d_gi[t, :, :D])
                _sigmoid_backward(dh_new * hmn[t], zg, grad_input=d_gi[t, :, D : 2 * D])
                d_gh[t, :, : 2 * D] = d_gi[t, :, : 2 * D]
                torch.mul(d_gi[t, :, 2 * D :], r, out=d_gh[t, :, 2 * D :])
                d_xpre[t] = _elu_backward(d_gi[t] @ w_ih, 1.0, 1.0, 1.0, True, x[t])
                if t > 0 or wants_state:  # the state before the first step takes a gradient only when it asks for one
                    carry_h = torch.addmm(kept, d_gh[t], w_hh)
                    carry_z = d_xpre[t] @ w1z

        low = torch.bfloat16 if ctx.bf16 else noise.dtype

        def rows(v: Tensor) -> Tensor:  # [L, B, k] -> [L·B, k]
            return v.reshape(L * B, -1)

        def grad(d: Tensor, v: Tensor) -> Tensor:  # a weight's gradient [out, in] over all L·B rows
            return (rows(d).t().to(low) @ rows(v).to(low)).to(noise.dtype)

        d_w1 = torch.zeros_like(w1)
        d_w1[:, :S] = grad(d_xpre, zs[:-1])  # the action's share takes its gradient through ``a_part``
        d_wq1 = torch.zeros_like(wq1)
        d_wq1[:, :D] = grad(d_qpre, hs[1:])  # the embedding's share through ``e_part``
        state_grads = (carry_h, carry_z) if wants_state else (None, None)
        return (None, None, d_xpre, d_qpre, None, *state_grads, None, d_w1, grad(d_gi, x), rows(d_gi).sum(0),
                grad(d_gh, hs[:-1]), rows(d_gh).sum(0), d_wq1, grad(d_o, q), rows(d_o).sum(0))  # fmt: skip


def _pack(lib: ctypes.CDLL, w: Tensor) -> Tensor:
    """``fast.blocks16(w)`` (the same values) by kernels.c's ``pack16``, from ``w`` or a transposed view of it."""
    assert w.dtype == torch.float32 and w.dim() == 2, f"_pack: a float32 matrix, got {w.dtype} {list(w.shape)}"
    K, N = w.shape
    out = w.new_empty(-(-N // 16), K, 1, 16)
    lib.pack16(w.data_ptr(), K, N, w.stride(0), w.stride(1), out.data_ptr())
    return out


def _struct(tensors: dict[str, Tensor], L: int, B: int, S: int, D: int, H: int, min_std: float,
            wants_state: bool) -> ckernels.ObserveLoop:  # fmt: skip
    """kernels.c's ``observe_loop`` over ``tensors`` (float32, contiguous; the caller keeps them alive through the
    call), the fields it lacks NULL."""
    for k, t in tensors.items():
        assert t.is_contiguous() and t.dtype == torch.float32, f"{k}: contiguous float32, got {t.dtype} {t.stride()}"
    ptrs = [tensors[k].data_ptr() if k in tensors else None for k in ckernels.OBSERVE_POINTERS]
    return ckernels.ObserveLoop(L, B, S, D, H, int(wants_state), min_std, *ptrs)
