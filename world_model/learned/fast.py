"""The planner's hot path: the RSSM's prior rollout and reward head, rearranged for speed.

``imagine_rewards(fused, start, actions, noise)`` computes exactly what ``model.reward(model.imagine(start,
actions))`` computes (same noise, same arithmetic up to float rounding) on one of two paths:

**C** (float32 on the CPU, where ``world_model/learned/kernels.c`` builds; ``ckernels``): the whole population in
one call. Its weights are packed once (``pack_weights``) into 16-column, K-major blocks; matmul
micro-kernels (12 rows x 32 columns of accumulators) apply the bias, ELU, GRU gates and the prior's sample
in their epilogues while the tile is in registers; a block of up to 252 rows (``block_rows``) is carried through
all H steps, reward head included, so its activations never leave L1/L2 (BENCHMARKS.md has the figures).

**Eager** (any device, or no C compiler): torch ops on fused weights, in row chunks:

* the action half of the GRU's input layer is applied to all H steps in one matmul before the loop
  (only the stochastic half, z_{t-1}, is left inside it). The input layer's ELU sits between it and the
  GRU's W_ih, so W_ih itself cannot be folded into it;
* the two matmuls that read h_t, the GRU's hidden projection W_hh (needed at step t+1) and the prior's
  first layer (step t), are one matmul with a concatenated weight;
* every op writes into buffers allocated once per call (``out=``, in-place activations), and h_t, z_t go
  straight into one ``[H, C, D + S]`` feature buffer, so the reward head reads it without a concat;
* the candidates are processed in row chunks (``chunk`` rows, the whole horizon each), so the
  elementwise work of a step stays in L2 cache instead of streaming ``[N, 600]`` tensors through memory;
* the reward head runs once per chunk over all H steps, after the recurrent loop;
* ELU and softplus are computed from vectorized exp/log passes (ATen's CPU ``elu`` and ``softplus``
  kernels measured 3x and 10x slower).

On both, noise is drawn once up front (the same draw as ``RSSM.imagine``) and nothing is read back to the
host. ``torch.compile`` was measured and does not pay here (CPU inductor, torch 2.13: 147 ms vs 131 ms eager
for one PlaNet evaluation, plus ~25 s of compilation), so there is no compiled variant.

``fused_weights(model)`` builds the rearranged weights and caches them on the model's parameters'
version counters, so an optimizer step (or ``load_state_dict``) invalidates the cache automatically.
On CUDA the eager path runs (``chunk=None`` for one chunk); a CUDA-graphs capture is not implemented.
"""

from __future__ import annotations

import ctypes
import functools
import math
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.learned import ckernels
from world_model.learned.rssm import RSSM, LatentState

#: Rows per chunk on the CPU: 128-500 measured alike at N=1000 (1 thread), all clearly better than 1000 or 32-64.
DEFAULT_CHUNK = 256


class UnsupportedModel(ValueError):
    """The RSSM's layers are not the Linear/ELU/GRUCell stack this fast path rearranges."""


@dataclass(frozen=True)
class FusedRSSM:
    """An RSSM's transition prior and reward head, weights transposed to ``[in, out]`` and fused.

    Sizes: D deter, S stoch, A action, U the transition's hidden width.
    """

    w_in_z: Tensor
    """``[S, U]`` the GRU input layer's weight on z_{t-1}."""
    w_in_a: Tensor
    """``[A, U]`` its weight on a_t (applied to all steps before the loop)."""
    b_in: Tensor
    """``[U]``."""
    w_ih: Tensor
    """``[U, 3D]`` the GRU's input projection (gates r, z, n)."""
    b_ih: Tensor
    """``[3D]``."""
    w_h: Tensor
    """``[D, 3D + U]`` W_hh and the prior's first layer, both reading h_t, as one matmul."""
    b_h: Tensor
    """``[3D + U]``."""
    w_prior: Tensor
    """``[U, 2S]`` the prior's output layer (mean, raw std)."""
    b_prior: Tensor
    """``[2S]``."""
    reward: tuple[tuple[Tensor, Tensor], ...]
    """The reward head's layers ``(W [in, out], b [out])``, ELU between them, input ``[h, z]``."""
    min_std: float
    """The prior's std floor."""
    value: tuple[tuple[Tensor, Tensor], ...] = ()
    """The value head's layers as ``reward``'s (empty without a value head): the bf16 kernel's terminal value."""
    scratch: dict = field(default_factory=dict, compare=False, repr=False)
    """Cached scratch tensors by (what, sizes..., thread), see ``_scratch``."""
    packed: dict = field(default_factory=dict, compare=False, repr=False)
    """The weights packed for the C path (``pack_weights``), built on first use."""

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        """``(D, S, A, U)``."""
        return self.w_h.shape[0], self.w_in_z.shape[0], self.w_in_a.shape[0], self.w_in_z.shape[1]

    def macs_per_transition(self) -> int:
        """Multiply-accumulates of every linear/GRU layer for one imagined transition, reward head included."""
        D, S, A, U = self.sizes
        macs = (S + A) * U + U * 3 * D + D * 3 * D + D * U + U * 2 * S
        return macs + sum(w.shape[0] * w.shape[1] for w, _ in self.reward)


def _layers(seq: nn.Module, who: str) -> list[nn.Linear]:
    """The Linear layers of a Linear, ELU, Linear, ... Sequential (ELU with alpha 1 between them)."""
    mods = list(seq.children()) if isinstance(seq, nn.Sequential) else []
    linears = mods[0::2]
    acts = mods[1::2]
    ok = bool(mods) and all(isinstance(m, nn.Linear) for m in linears)
    ok = ok and all(isinstance(m, nn.ELU) and m.alpha == 1.0 for m in acts)
    if not ok:
        raise UnsupportedModel(f"fast path: {who} must be Linear, ELU, ..., got {seq}")
    return linears  # type: ignore[return-value]


def fuse(model: RSSM) -> FusedRSSM:
    """Rearrange ``model``'s transition prior and reward head (detached copies, on the model's device)."""
    pre = _layers(model.pre_gru, "pre_gru")
    prior = _layers(model.prior_net, "prior_net")
    head = _layers(model.reward_head, "reward_head")
    value = _layers(model.value_head, "value_head") if model.value_head is not None else []
    if len(pre) != 1 or len(prior) != 2 or not isinstance(model.gru, nn.GRUCell) or model.gru.bias is False:
        raise UnsupportedModel("fast path: expects pre_gru Linear+ELU, prior_net Linear+ELU+Linear, a biased GRUCell")
    S = model.stoch_size
    with torch.no_grad():
        w_in = pre[0].weight.detach()
        gru = model.gru

        def t(x: Tensor) -> Tensor:
            return x.detach().t().contiguous()

        return FusedRSSM(
            w_in_z=t(w_in[:, :S]),
            w_in_a=t(w_in[:, S:]),
            b_in=pre[0].bias.detach().clone(),
            w_ih=t(gru.weight_ih),
            b_ih=gru.bias_ih.detach().clone(),
            w_h=t(torch.cat([gru.weight_hh, prior[0].weight], 0)),
            b_h=torch.cat([gru.bias_hh, prior[0].bias]).detach().clone(),
            w_prior=t(prior[1].weight),
            b_prior=prior[1].bias.detach().clone(),
            reward=tuple((t(lin.weight), lin.bias.detach().clone()) for lin in head),
            min_std=float(model.min_std),
            value=tuple((t(lin.weight), lin.bias.detach().clone()) for lin in value),
        )


# One cached FusedRSSM per model, keyed by its parameters' identities and version counters (every
# in-place update, e.g. an optimizer step or load_state_dict, bumps a version).
_CACHE: weakref.WeakKeyDictionary[nn.Module, tuple[tuple[tuple[int, int], ...], FusedRSSM]] = (
    weakref.WeakKeyDictionary()
)


def _key(model: RSSM) -> tuple[tuple[int, int], ...]:
    # A plain walk of the modules' own dicts: checked every evaluation, and ``Module.parameters()``'s generators
    # cost ten times as much (a replaced submodule or parameter still changes the key).
    key: list[tuple[int, int]] = []
    todo: list[nn.Module] = [model.pre_gru, model.gru, model.prior_net, model.reward_head]
    while todo:
        m = todo.pop()
        key.extend((id(p), p._version) for p in m._parameters.values() if p is not None)
        todo.extend(c for c in m._modules.values() if c is not None)
    return tuple(key)


def fused_weights(model: RSSM) -> FusedRSSM:
    """``fuse(model)``, cached until any of the model's transition or reward parameters changes."""
    key = _key(model)
    hit = _CACHE.get(model)
    if hit is not None and hit[0] == key:
        return hit[1]
    fused = fuse(model)
    _CACHE[model] = (key, fused)
    return fused


def clear_caches(model: RSSM) -> None:
    """Forget ``model``'s cached fused weights and scratch buffers (they are rebuilt on the next use)."""
    _CACHE.pop(model, None)


def draw_noise(
    batch: int,
    horizon: int,
    stoch: int,
    sample: bool,
    generator: torch.Generator | None,
    device: torch.device,
    out: Tensor | None = None,
) -> Tensor | None:
    """The prior noise ``[H, B, S]``, the same draw ``RSSM.imagine`` makes (None when not sampling), into
    ``out`` when given (``noise_buffer``: the same numbers without a fresh 1.4 MB allocation per call)."""
    if not sample:
        return None
    return torch.randn((horizon, batch, stoch), generator=generator, device=device, dtype=torch.float32, out=out)


#: Scratch objects a thread keeps per fused model before it drops its own (a sweep over many shapes).
SCRATCH_PER_THREAD = 8


def _scratch(f: FusedRSSM, key: tuple, make: Callable[[], object]) -> object:
    """``f``'s cached scratch object for ``key`` and the calling thread, made on first use. A thread only
    ever drops its own entries, so one in use by another thread stays cached (and alive in its caller)."""
    ident = threading.get_ident()
    key = (*key, ident)
    obj = f.scratch.get(key)
    if obj is None:
        mine = [k for k in list(f.scratch) if k[-1] == ident]
        if len(mine) >= SCRATCH_PER_THREAD:
            for k in mine:
                f.scratch.pop(k, None)
        obj = f.scratch[key] = make()
    return obj


def noise_buffer(f: FusedRSSM, batch: int, horizon: int) -> Tensor:
    """A cached ``[H, B, S]`` float32 tensor for ``draw_noise(out=...)``, one per thread: its contents last
    until the next draw into it on that thread. A normal tensor even when first asked for under
    ``torch.inference_mode()``, so that draws outside it may still write it."""
    S, device = f.sizes[1], f.w_h.device

    def make() -> Tensor:
        with torch.inference_mode(False):
            return torch.empty(horizon, batch, S, device=device, dtype=torch.float32)

    return _scratch(f, ("noise", horizon, batch), make)


#: Rows of the reward head's input processed at a time (a multiple of the chunk): ~1000 rows keep its
#: hidden activations in L2 while the matmuls stay large.
REWARD_ROWS = 1024


class _Buffers:
    """Scratch tensors for chunks of up to C rows; ``take(c)`` views them, contiguous, for c rows.

    Each buffer is one flat allocation, so a short last chunk still gets contiguous tensors. They are
    cached between calls (``buffers``): fresh large allocations are zero pages, and faulting them in
    on every call cost as much as the reward head's matmuls.
    """

    def __init__(self, f: FusedRSSM, C: int, H: int, device: torch.device) -> None:
        D, S, _, U = f.sizes
        widths = [w.shape[1] for w, _ in f.reward[:-1]]
        self.reward_steps = max(1, min(H, REWARD_ROWS // C))
        R = self.reward_steps
        # name -> shape as a function of the chunk's rows c
        self.shapes = {
            "a_proj": lambda c: (H, c, U), "x": lambda c: (c, U), "gi": lambda c: (c, 3 * D),
            "hh": lambda c: (c, 3 * D + U), "gates": lambda c: (c, 2 * D), "n": lambda c: (c, D),
            "stats": lambda c: (c, 2 * S), "std": lambda c: (c, S), "feat": lambda c: (H, c, D + S),
            "scratch": lambda c: (R * c, max([U, *widths])), "reward": lambda c: (H * c, 1),
            **{f"hidden{i}": (lambda c, w=w: (R * c, w)) for i, w in enumerate(widths)},
        }  # fmt: skip
        self.flat = {k: torch.empty(math.prod(shape(C)), device=device, dtype=f.w_h.dtype)
                     for k, shape in self.shapes.items()}  # fmt: skip

    def take(self, c: int) -> dict[str, Tensor]:
        out = {}
        for k, shape in self.shapes.items():
            size = shape(c)
            out[k] = self.flat[k][: math.prod(size)].view(size)
        return out


def buffers(f: FusedRSSM, C: int, H: int) -> _Buffers:
    """The cached scratch buffers for chunks of C rows and horizon H (one set per thread)."""
    return _scratch(f, ("chunks", C, H), lambda: _Buffers(f, C, H, f.w_h.device))


def softplus_(x: Tensor, out: Tensor) -> Tensor:
    """softplus(x) = max(x, log(1 + exp(min(x, 20)))) into ``out`` (ATen's CPU kernel is ~10x slower).

    Within 1e-6 of ``F.softplus`` (the only difference: log(1 + e^x) for very negative x rounds to 0).
    """
    if x.device.type != "cpu":
        return out.copy_(F.softplus(x))
    torch.clamp_max(x, 20.0, out=out)
    out.exp_().add_(1.0).log_()
    return torch.maximum(out, x, out=out)


def elu_(x: Tensor, scratch: Tensor) -> Tensor:
    """ELU (alpha 1) in place as max(x, exp(min(x, 0)) - 1), using ``scratch`` (>= x's numel) for exp.

    ATen's CPU ``elu``/``expm1`` kernels are not vectorized (1.3 ns per element here, as much as the
    GRU's gates together); four vectorized passes through a cached buffer cost a third of that. The
    result differs from ``F.elu`` by the rounding of ``exp - 1`` near 0 (~1e-7 absolute).
    """
    if x.device.type != "cpu":
        return F.elu_(x)
    e = scratch.view(-1)[: x.numel()].view(x.shape)
    torch.clamp_max(x, 0.0, out=e)
    e.exp_().sub_(1.0)
    return torch.maximum(x, e, out=x)


def _chunk_rewards(
    f: FusedRSSM,
    h0: Tensor,
    z0: Tensor,
    actions: Tensor,
    noise: Tensor | None,
    buf: dict[str, Tensor],
    feat: Tensor,
    out: Tensor,
    reward_steps: int,
) -> None:
    """The eager path, one chunk: start ``h0 [C, D]``, ``z0 [C, S]``, actions ``[C, H, A]``, noise ``[H, C, S]``
    -> ``out [C, H]``. Writes h_t, z_t into ``feat [H, C, D + S]``; ``buf`` holds the chunk's scratch tensors.
    """
    C, H, A = actions.shape
    D, S, _, U = f.sizes
    a_proj, x, gi, hh, gates, n, stats, std = (buf[k] for k in ("a_proj", "x", "gi", "hh", "gates", "n", "stats",
                                                                 "std"))  # fmt: skip
    torch.addmm(f.b_in, actions.transpose(0, 1).reshape(H * C, A), f.w_in_a, out=a_proj.view(H * C, U))
    gh = hh[:, : 3 * D]
    torch.addmm(f.b_h[: 3 * D], h0, f.w_h[:, : 3 * D], out=gh)
    h_prev, z_prev = h0, z0
    for t in range(H):
        # GRU input: ELU(W z_{t-1} + (W a_t + b)), then its projection onto the three gates.
        torch.addmm(a_proj[t], z_prev, f.w_in_z, out=x)
        elu_(x, buf["scratch"])
        torch.addmm(f.b_ih, x, f.w_ih, out=gi)
        # r, u = σ(gi + gh); n = tanh(gi_n + r * gh_n); h = (1 - u) n + u h_prev = lerp(n, h_prev, u).
        torch.add(gi[:, : 2 * D], gh[:, : 2 * D], out=gates)
        gates.sigmoid_()
        torch.addcmul(gi[:, 2 * D :], gates[:, :D], gh[:, 2 * D :], out=n)
        n.tanh_()
        h = feat[t, :, :D]
        torch.lerp(n, h_prev, gates[:, D:], out=h)
        # h_t through W_hh (for step t+1) and the prior's first layer (for step t) in one matmul.
        if t < H - 1:
            torch.addmm(f.b_h, h, f.w_h, out=hh)
        else:
            torch.addmm(f.b_h[3 * D :], h, f.w_h[:, 3 * D :], out=hh[:, 3 * D :])
        p = hh[:, 3 * D :]
        elu_(p, buf["scratch"])
        torch.addmm(f.b_prior, p, f.w_prior, out=stats)
        z = feat[t, :, D:]
        if noise is None:
            z.copy_(stats[:, :S])
        else:
            softplus_(stats[:, S:], std).add_(f.min_std)
            torch.addcmul(stats[:, :S], std, noise[t], out=z)
        h_prev, z_prev = h, z
    # The reward head once over all H steps, reward_steps steps' rows at a time (their activations in L2).
    rows, reward, block = feat.view(H * C, D + S), buf["reward"], reward_steps * C
    for r0 in range(0, H * C, block):
        y = rows[r0 : r0 + block]
        for i, (w, b) in enumerate(f.reward[:-1]):
            hidden = buf[f"hidden{i}"][: y.shape[0]]
            torch.addmm(b, y, w, out=hidden)
            y = elu_(hidden, buf["scratch"])
        w, b = f.reward[-1]
        torch.addmm(b, y, w, out=reward[r0 : r0 + block])
    out.copy_(reward.view(H, C).t())


#: Rows the C imagination carries through all H steps at a time, largest first: multiples of 4 (its micro-
#: tiles are 12 and 6 rows, a block's last ones 8/4 and 4/2). More rows reuse each weight panel from L1 over
#: more micro-tiles: at N=1000, 168-504 rows measured 2-3 % faster than 48 (padding alike); beyond 252 the
#: block's activations outgrow L2.
BLOCK_ROWS = tuple(range(252, 0, -4))


@functools.lru_cache(maxsize=256)  # asked every evaluation with the same few (batch, threads)
def block_rows(batch: int, threads: int = 1) -> int:
    """The row block for ``batch`` rows split over ``threads``: the largest whose busiest thread computes at most
    1 % more rows (padding included) than the best choice would (B=1000: 252, 4 blocks, 1008 rows; B=100: one
    block of 100, or on two threads two of 52; B=4000: 252, 0.8 % padding, over 200 with none)."""

    def busiest(r: int) -> int:
        return math.ceil(math.ceil(batch / r) / threads) * r

    least = min(busiest(r) for r in BLOCK_ROWS)
    return next(r for r in BLOCK_ROWS if busiest(r) <= 1.01 * least)


def blocks16(w: Tensor, groups: int = 1) -> Tensor:
    """``w [K, G n]`` (G column groups of n) -> ``[ceil(n/16), K, G, 16]``: for each 16-column block, the G
    groups' columns side by side, K-major, zero-padded (the layout kernels.c's micro-kernels stream)."""
    K, n = w.shape[0], w.shape[1] // groups
    nb = -(-n // 16)
    parts = [F.pad(g, (0, 16 * nb - n)).reshape(K, nb, 16) for g in w.split(n, 1)]
    return torch.stack(parts, 2).permute(1, 0, 2, 3).contiguous()


def _bias16(b: Tensor, groups: int = 1) -> Tensor:
    """``b [G n]`` -> ``[ceil(n/16), G, 16]``, the biases matching ``blocks16``'s columns."""
    n = b.shape[0] // groups
    nb = -(-n // 16)
    return torch.stack([F.pad(g, (0, 16 * nb - n)).reshape(nb, 16) for g in b.split(n)], 1).contiguous()


@dataclass(frozen=True)
class PackedWeights:
    """A FusedRSSM's weights packed for kernels.c's ``rssm_imagine``, and the struct pointing at them."""

    tensors: dict[str, Tensor]
    """The packed weights (kept alive here: the struct holds raw pointers into them)."""
    struct: ckernels.RSSMWeights
    """kernels.c's ``rssm_weights``."""


def _pack_head(layers: tuple[tuple[Tensor, Tensor], ...]) -> list[tuple[Tensor, Tensor]]:
    """A head's ``(W [in, out], b)`` layers as kernels.c reads them: ``blocks16`` weights and ``_bias16`` biases,
    except the last layer (one output), when not also the first, which is a dot product per row there: a plain
    vector ``[pad16(in)]``."""
    return [(blocks16(w) if i == 0 or i < len(layers) - 1 else F.pad(w[:, 0], (0, -w.shape[0] % 16)), _bias16(b))
            for i, (w, b) in enumerate(layers)]  # fmt: skip


def pack_weights(f: FusedRSSM) -> PackedWeights:
    """``f`` packed for the C imagination, cached on ``f`` (a FusedRSSM's weights never change)."""
    hit = f.packed.get("c")
    if hit is not None:
        return hit
    assert len(f.reward) <= ckernels.MAX_HEAD, f"at most {ckernels.MAX_HEAD} reward layers, got {len(f.reward)}"
    D, S, A, U = f.sizes
    b_ih, b_hh = f.b_ih, f.b_h[: 3 * D]
    gate_bias = torch.cat([b_ih[: 2 * D] + b_hh[: 2 * D], b_ih[2 * D :], b_hh[2 * D :]])  # r, u summed; n's apart
    tensors = {
        "w_x": blocks16(torch.cat([f.w_in_z, f.w_in_a])), "b_x": _bias16(f.b_in),
        "w_gx": blocks16(f.w_ih, 3), "w_gh": blocks16(f.w_h[:, : 3 * D], 3), "b_g": _bias16(gate_bias, 4),
        "w_p1": blocks16(f.w_h[:, 3 * D :]), "b_p1": _bias16(f.b_h[3 * D :]),
        "w_p2": blocks16(f.w_prior, 2), "b_p2": _bias16(f.b_prior, 2),
    }  # fmt: skip
    head = _pack_head(f.reward)
    n = ckernels.MAX_HEAD
    struct = ckernels.RSSMWeights(
        D, S, U, A, *(t.data_ptr() for t in tensors.values()), len(head),
        (ctypes.c_int64 * n)(*(w.shape[1] for w, _ in f.reward)),
        (ctypes.c_void_p * n)(*(w.data_ptr() for w, _ in head)),
        (ctypes.c_void_p * n)(*(b.data_ptr() for _, b in head)),
        f.min_std,
    )  # fmt: skip
    for i, (w, b) in enumerate(head):
        tensors[f"w_head{i}"], tensors[f"b_head{i}"] = w, b
    packed = PackedWeights(tensors, struct)
    f.packed["c"] = packed
    return packed


def _pairs(blocks: Tensor, *parts: int) -> Tensor:
    """``blocks16``'s ``[nb, K, G, 16]`` -> kernels.c's bf16 pairs ``[nb, sum ceil(K_i/2), G, 16]`` (int32 words):
    each of ``parts`` (the K_i of the layer's inputs, in order) zero-padded to even, then k and k + 1 side by side
    in one word (k in the low half), rounded to bfloat16 (nearest even, as the kernels round the inputs)."""
    nb, _, G, _ = blocks.shape
    out = []
    for part in blocks.split(list(parts), 1):
        K = part.shape[1]
        padded = F.pad(part, (0, 0, 0, 0, 0, K % 2))
        pairs = padded.reshape(nb, -1, 2, G, 16).permute(0, 1, 3, 4, 2).to(torch.bfloat16).contiguous()
        out.append(pairs.view(torch.int32).squeeze(-1))
    return torch.cat(out, 1).contiguous()


def _head_pairs(blocks: list[Tensor], D: int, S: int) -> list[Tensor]:
    """A head's layers (``pack_weights``' layout) as pairs, on [h, z] first; the 1-wide last layer, when not also
    the first, stays kernels.c's float32 dot product (not packed)."""
    out = []
    for i, w in enumerate(blocks):
        if i > 0 and i == len(blocks) - 1:
            break
        out.append(_pairs(w, D, S) if i == 0 else _pairs(w, w.shape[1]))
    return out


@dataclass(frozen=True)
class PackedPairs:
    """A FusedRSSM's matmul weights packed as bfloat16 pairs for ``rssm_imagine_bf16``, and its struct."""

    tensors: dict[str, Tensor]
    """The packed weights (kept alive here: the struct holds raw pointers into them)."""
    struct: ckernels.RSSMPairs
    """kernels.c's ``rssm_pairs``."""


def pack_pairs(f: FusedRSSM) -> PackedPairs:
    """``f``'s matmul weights for the bf16 imagination (the biases and the head's last layer stay
    ``pack_weights``'), cached on ``f``."""
    hit = f.packed.get("bf16")
    if hit is not None:
        return hit
    D, S, A, U = f.sizes
    t = pack_weights(f).tensors
    tensors = {"w_x": _pairs(t["w_x"], S, A), "w_gx": _pairs(t["w_gx"], U), "w_gh": _pairs(t["w_gh"], D),
               "w_p1": _pairs(t["w_p1"], D), "w_p2": _pairs(t["w_p2"], U)}  # fmt: skip
    head = _head_pairs([t[f"w_head{i}"] for i in range(len(f.reward))], D, S)
    value = _pack_head(f.value)  # laid out as the reward head
    value_q = _head_pairs([w for w, _ in value], D, S)
    assert len(f.value) <= ckernels.MAX_HEAD, f"at most {ckernels.MAX_HEAD} value layers, got {len(f.value)}"
    for name, layers in (("w_head", head), ("w_value_q", value_q), ("w_value", [w for w, _ in value]),
                         ("b_value", [b for _, b in value])):  # fmt: skip
        for i, x in enumerate(layers):
            tensors[f"{name}{i}"] = x
    n = ckernels.MAX_HEAD

    def ptrs(xs: list[Tensor]) -> ctypes.Array:
        return (ctypes.c_void_p * n)(*(x.data_ptr() for x in xs))

    struct = ckernels.RSSMPairs(*(tensors[k].data_ptr() for k in ("w_x", "w_gx", "w_gh", "w_p1", "w_p2")), ptrs(head),
                                len(value), (ctypes.c_int64 * n)(*(w.shape[1] for w, _ in f.value)),
                                ptrs([w for w, _ in value]), ptrs([b for _, b in value]), ptrs(value_q))  # fmt: skip
    packed = PackedPairs(tensors, struct)
    f.packed["bf16"] = packed
    return packed


_POOL: dict[int, ThreadPoolExecutor] = {}  # threads -> the pool that runs the C path's other row ranges


def _imagine_c(lib: ctypes.CDLL, f: FusedRSSM, h0: Tensor, z0: Tensor, actions: Tensor, noise: Tensor | None,
               rewards: Tensor, feat: Tensor | None, bf16: bool = False, values: Tensor | None = None) -> None:
    """All B rows through ``rssm_imagine`` (``bf16``: ``rssm_imagine_bf16``): ``actions [B, H, A]``, ``noise
    [H, B, S]`` -> ``rewards [B, H]`` and, when given, ``feat [B, H, D + S]`` (every argument float32, contiguous
    where it is read as a block; ``h0``, ``z0`` with unit column stride, rows at any stride); with ``bf16``, when
    given, ``values [B]`` (contiguous) gets the value head's V at each row's last state.

    Rows are independent, so with ``torch.get_num_threads()`` > 1 the row blocks are split into that many
    ranges, one call each on a thread pool (ctypes releases the GIL): the C path uses the cores torch would."""
    B, H, _ = actions.shape
    w = ctypes.byref(pack_weights(f).struct)
    R = block_rows(B, torch.get_num_threads())
    pairs = ctypes.byref(pack_pairs(f).struct) if bf16 else None
    work_floats = int(lib.rssm_workspace_bf16(w, pairs, R, H) if bf16 else lib.rssm_workspace(w, R, H))

    def run(r0: int, r1: int) -> None:
        n = None if noise is None else noise[:, r0:r1]
        ft = None if feat is None else feat[r0:r1]
        n_ptr, n_st, n_ld = (None, 0, 0) if n is None else (n.data_ptr(), n.stride(0), n.stride(1))
        f_ptr, f_st, f_ld = (None, 0, 0) if ft is None else (ft.data_ptr(), ft.stride(1), ft.stride(0))
        # cached per thread; the local name keeps it alive through the call even if the cache drops it
        work = _scratch(f, ("work", work_floats), lambda: torch.empty(work_floats, dtype=torch.float32))
        args = (r1 - r0, H, R, h0[r0].data_ptr(), h0.stride(0), z0[r0].data_ptr(), z0.stride(0),
                actions[r0].data_ptr(), n_ptr, n_st, n_ld, rewards[r0].data_ptr(), rewards.stride(0), f_ptr, f_st,
                f_ld, work.data_ptr())  # fmt: skip
        if pairs is None:
            lib.rssm_imagine(w, *args)
        elif lib.rssm_imagine_bf16(w, pairs, *args[:-1], None if values is None else values[r0:].data_ptr(),
                                   1, args[-1]) != 0:
            raise RuntimeError("rssm_imagine_bf16 is not built here (the compiler does not target AVX512_BF16)")

    blocks = -(-B // R)
    threads = min(torch.get_num_threads(), blocks)
    if threads <= 1:
        run(0, B)
        return
    pool = _POOL.get(threads)
    if pool is None:
        pool = _POOL[threads] = ThreadPoolExecutor(threads - 1, thread_name_prefix="latent-mpc-c")
    edges = [min(B, R * (blocks * i // threads)) for i in range(threads + 1)]
    ranges = [(r0, r1) for r0, r1 in zip(edges[:-1], edges[1:], strict=True) if r1 > r0]
    jobs = [pool.submit(run, r0, r1) for r0, r1 in ranges[1:]]
    run(*ranges[0])  # this thread takes the first range
    for job in jobs:
        job.result()


def _kernels(kernels: bool | None, fused: FusedRSSM) -> ctypes.CDLL | None:
    """The C kernels if asked for and usable: float32 weights on the CPU (they read raw float32 memory) and a
    reward head of at most ``ckernels.MAX_HEAD`` layers ending in one output."""
    head_ok = len(fused.reward) <= ckernels.MAX_HEAD and fused.reward[-1][0].shape[1] == 1
    if kernels is False or fused.w_h.device.type != "cpu" or fused.w_h.dtype != torch.float32 or not head_ok:
        if kernels:
            raise RuntimeError(f"the fast path's C kernels need float32 CPU weights and a reward head of at most "
                               f"{ckernels.MAX_HEAD} layers, got {fused.w_h.dtype} on {fused.w_h.device}, "
                               f"{len(fused.reward)} layers")  # fmt: skip
        return None
    lib = ckernels.load()
    if lib is None and kernels:
        raise RuntimeError(f"the fast path's C kernels are not available: {ckernels.why_not()}")
    return lib


def imagine_rewards(
    fused: FusedRSSM,
    start: LatentState,
    actions: Tensor,
    noise: Tensor | None,
    chunk: int | None = DEFAULT_CHUNK,
    keep_states: bool = False,
    kernels: bool | None = None,
    bf16: bool = False,
    values: Tensor | None = None,
) -> tuple[Tensor, LatentState | None]:
    """Predicted rewards ``[B, H]`` of imagining ``actions [B, H, A]`` from ``start [B]``.

    Equals ``model.reward(model.imagine(start, actions))`` when ``noise [H, B, S]`` is the draw
    ``imagine`` would make (``draw_noise``), or None for the prior mean. ``chunk`` rows are imagined at a
    time (None: all at once). With ``keep_states`` the imagined states ``[B, H]`` are returned too.
    ``kernels``: use the C path (``world_model.learned.ckernels``) on the CPU; None: when it loads, False: never
    (eager torch; True raises if it cannot be loaded). ``chunk`` only matters on the eager path. ``bf16``: the C
    path's matmuls in bfloat16 (``rssm_imagine_bf16``: the results differ by bfloat16's rounding); RuntimeError
    where the kernels are not built for AVX512_BF16. ``values [B]`` (bf16 only, a model with a value head): filled
    with V at each row's last imagined state, from the same kernel call.
    """
    D, S, A, _ = fused.sizes
    B, H = actions.shape[:2]
    assert tuple(actions.shape) == (B, H, A), f"actions must be [B, H, {A}], got {list(actions.shape)}"
    assert tuple(start.deter.shape) == (B, D) and tuple(start.stoch.shape) == (B, S), (
        f"start must be deter [{B}, {D}], stoch [{B}, {S}], got {list(start.deter.shape)}, {list(start.stoch.shape)}"
    )
    assert noise is None or tuple(noise.shape) == (H, B, S), f"noise must be [{H}, {B}, {S}], got {list(noise.shape)}"
    device = fused.w_h.device
    C = B if chunk is None else max(1, min(int(chunk), B))
    # Outputs are allocated outside inference mode so callers may use them freely (in-place ops, autograd).
    rewards = torch.empty(B, H, device=device, dtype=torch.float32)  # float32 whatever the default dtype: C writes it
    feat_all = torch.empty(B, H, D + S, device=device, dtype=torch.float32) if keep_states else None
    with torch.inference_mode():
        actions = actions.to(device, torch.float32)
        h0, z0 = start.deter.to(device, torch.float32), start.stoch.to(device, torch.float32)
        if noise is not None:
            noise = noise.to(device, torch.float32)
        if values is not None:
            if not bf16 or not fused.value:
                raise ValueError("values come from the bf16 kernel's value head: give bf16=True and a value model")
            assert values.shape == (B,) and values.dtype == torch.float32 and values.is_contiguous(), (
                f"values must be a contiguous float32 [{B}], got {list(values.shape)} {values.dtype}"
            )
        if bf16 and kernels is False:
            raise ValueError("bf16 imagination runs in the C kernels: it cannot be had with kernels=False")
        lib = _kernels(True if bf16 else kernels, fused)
        if bf16 and (lib is None or not lib.rssm_has_bf16()):
            raise RuntimeError("bf16 imagination needs the C kernels built for a CPU with AVX512_BF16")
        if lib is not None:
            # start rows are copied in by C from any row stride (0 for one belief broadcast over the rows)
            h0, z0 = (x if x.stride(-1) == 1 else x.contiguous() for x in (h0, z0))
            actions = actions.contiguous()
            noise = None if noise is None else noise.contiguous()
            _imagine_c(lib, fused, h0, z0, actions, noise, rewards, feat_all, bf16, values)
        else:
            scratch = buffers(fused, C, H)
            for c0 in range(0, B, C):
                rows = slice(c0, min(c0 + C, B))
                buf = scratch.take(rows.stop - c0)
                _chunk_rewards(fused, h0[rows], z0[rows], actions[rows], None if noise is None else noise[:, rows], buf,
                               buf["feat"], rewards[rows], scratch.reward_steps)  # fmt: skip
                if feat_all is not None:
                    feat_all[rows].copy_(buf["feat"].transpose(0, 1))
    states = None if feat_all is None else LatentState(feat_all[..., :D], feat_all[..., D:])
    return rewards, states
