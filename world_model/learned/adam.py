"""Adam through torch's fused kernel, without ``torch.optim``.

``torch.optim.Optimizer`` imports ``torch._dynamo`` the first time one is built, a fixed cost of every training
process that the fused update does not otherwise pay. ``FusedAdam`` calls the same kernel (``torch._fused_adam_``)
with the same arguments as ``torch.optim.Adam(fused=True)``, so its steps are bit-identical to it, and its
``state_dict`` has torch's layout, so a checkpoint written by either loads into the other. Unlike torch's, it bumps
the parameters' version counters after each step: the kernel writes them in place without doing so, and the
planner's cache of rearranged weights (``fast.fused_weights``) is keyed on those counters.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import Tensor

# The fixed options of each group, as torch.optim.Adam(fused=True) writes them into its state_dict (lr, betas and
# eps come from the constructor).
_OPTIONS = {"weight_decay": 0, "amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
            "differentiable": False, "fused": True, "decoupled_weight_decay": False}  # fmt: skip


class FusedAdam:
    """Adam (no weight decay, no amsgrad) over ``params``: parameters, or groups ``{"params": [...], "lr": x}``
    (a group without ``lr`` takes ``lr``). The subset of ``torch.optim.Adam``'s interface that training uses:
    ``param_groups``, ``state``, ``zero_grad``, ``step``, ``state_dict`` and ``load_state_dict``."""

    def __init__(self, params: Iterable[Any], lr: float, eps: float = 1e-8, betas: tuple[float, float] = (0.9, 0.999)):
        items = list(params)
        groups = items if items and isinstance(items[0], Mapping) else [{"params": items}]
        self.param_groups: list[dict[str, Any]] = []
        for g in groups:
            ps = list(g["params"])
            for p in ps:
                if not (isinstance(p, Tensor) and p.is_floating_point()):
                    raise ValueError(f"FusedAdam takes floating-point parameters, got {type(p).__name__}")
            self.param_groups.append({"lr": g.get("lr", lr), "betas": betas, "eps": eps, **_OPTIONS, "params": ps})
        seen = [id(p) for g in self.param_groups for p in g["params"]]
        if len(set(seen)) != len(seen):
            raise ValueError("FusedAdam: a parameter appears in more than one group")
        self.state: dict[Tensor, dict[str, Tensor]] = {}

    def _params(self) -> list[Tensor]:
        return [p for g in self.param_groups for p in g["params"]]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self._params():
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient (the others, and their state, stay as they are)."""
        for g in self.param_groups:
            with_grad = [p for p in g["params"] if p.grad is not None]
            by_kind: dict[tuple[torch.device, torch.dtype], list[Tensor]] = {}
            for p in with_grad:
                if p.grad.is_sparse:
                    raise RuntimeError("FusedAdam does not take sparse gradients")
                if p not in self.state:  # lazily, as torch does: zero moments, a float32 step on the param's device
                    keep = torch.preserve_format
                    self.state[p] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                                     "exp_avg": torch.zeros_like(p, memory_format=keep),
                                     "exp_avg_sq": torch.zeros_like(p, memory_format=keep)}  # fmt: skip
                by_kind.setdefault((p.device, p.dtype), []).append(p)
            beta1, beta2 = g["betas"]
            for ps in by_kind.values():
                st = [self.state[p] for p in ps]
                steps = [s["step"] for s in st]
                torch._foreach_add_(steps, 1)
                torch._fused_adam_(ps, [p.grad for p in ps], [s["exp_avg"] for s in st],
                                   [s["exp_avg_sq"] for s in st], [], steps, amsgrad=False, lr=g["lr"], beta1=beta1,
                                   beta2=beta2, weight_decay=0.0, eps=g["eps"], maximize=False, grad_scale=None,
                                   found_inf=None)  # fmt: skip
            if with_grad:
                torch.autograd.graph.increment_version(with_grad)

    def state_dict(self) -> dict[str, Any]:
        """torch.optim's layout: each parameter by its index over the groups in order, state for those stepped."""
        index = {id(p): i for i, p in enumerate(self._params())}
        groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [index[id(p)] for p in g["params"]]}
                  for g in self.param_groups]  # fmt: skip
        state = {index[id(p)]: dict(s) for p, s in self.state.items()}
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, saved: Mapping[str, Any]) -> None:
        """A state_dict of this optimizer or of ``torch.optim.Adam`` over the same groups: the moments and steps,
        and each group's saved options (its ``lr``), as torch's own ``load_state_dict`` takes them."""
        groups = saved["param_groups"]
        if len(groups) != len(self.param_groups) or any(
            len(a["params"]) != len(b["params"]) for a, b in zip(groups, self.param_groups, strict=True)
        ):
            sizes = [len(g["params"]) for g in groups], [len(g["params"]) for g in self.param_groups]
            raise ValueError(f"optimizer state has groups of sizes {sizes[0]}, this optimizer {sizes[1]}")
        for g in groups:
            if g.get("amsgrad") or g.get("weight_decay") or g.get("maximize"):
                raise ValueError("FusedAdam loads only plain Adam state (no amsgrad, weight_decay or maximize)")
        by_index = {i: p for g, mine in zip(groups, self.param_groups, strict=True)
                    for i, p in zip(g["params"], mine["params"], strict=True)}  # fmt: skip
        state: dict[Tensor, dict[str, Tensor]] = {}
        for i, s in saved["state"].items():
            p = by_index[i]
            state[p] = {"step": s["step"].to(dtype=torch.float32, device=p.device, copy=True),
                        "exp_avg": s["exp_avg"].to(dtype=p.dtype, device=p.device, copy=True),
                        "exp_avg_sq": s["exp_avg_sq"].to(dtype=p.dtype, device=p.device, copy=True)}  # fmt: skip
        self.state = state
        for g, mine in zip(groups, self.param_groups, strict=True):
            mine.update({k: v for k, v in g.items() if k != "params"}, fused=True, foreach=None)


# What make_adam returns: torch's Adam for the eager update, FusedAdam for the fused one.
Adam = torch.optim.Adam | FusedAdam
