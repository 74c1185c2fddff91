"""Policy files: ``policy_search.py``'s ``OUT/policy.pt``, read by ``run_mpc.py --policy`` / ``--policy-prior``.

One ``torch.save``d dict of plain data (loads with ``weights_only=True``): format, kind, obs_dim, action
bounds, normalization, hidden width, θ, and an ``extra`` dict; written atomically (``data.atomic``).
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from data import atomic
from planner.policies import Policy, make_policy

FORMAT = "latent-mpc/policy/1"


class PolicyError(ValueError):
    """A policy file is missing, unreadable or malformed; the message names the file."""


def save_policy(path: str | os.PathLike[str], policy: Policy, theta: Tensor, extra: dict[str, Any] | None = None
                ) -> Path:  # fmt: skip
    """Write ``policy`` with parameters ``theta [dim]`` to ``path`` atomically (temp file + rename)."""
    theta = torch.as_tensor(theta, dtype=torch.float32).detach().cpu().reshape(-1)
    if theta.numel() != policy.dim:
        raise ValueError(f"theta must have {policy.dim} entries for {policy!r}, got {theta.numel()}")
    payload = {"format": FORMAT, **policy.to_dict(), "theta": theta.clone(), "extra": dict(extra or {})}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return atomic.write_bytes(path, buf.getvalue())


def load_policy(path: str | os.PathLike[str]) -> tuple[Policy, Tensor]:
    """The policy and its θ ``[dim]`` saved at ``path``; PolicyError naming the file if it is not a valid one."""
    path = Path(path)
    if not path.is_file():
        raise PolicyError(f"{path}: no policy file there")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, bad pickle: torch raises many kinds
        first = (str(e).strip().splitlines() or [""])[0][:160]  # torch's messages run to many lines
        raise PolicyError(f"{path}: unreadable or corrupt policy file ({type(e).__name__}: {first})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise PolicyError(f"{path}: not a policy file (format {got!r}, expected {FORMAT!r})")
    try:
        kind = payload["kind"]
        policy = make_policy(
            kind, int(payload["obs_dim"]), payload["low"], payload["high"], payload["obs_mean"], payload["obs_std"],
            hidden=int(payload["hidden"]) if kind == "mlp" else 16,
        )  # fmt: skip
        theta = torch.as_tensor(payload["theta"], dtype=torch.float32).reshape(-1)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise PolicyError(f"{path}: malformed policy file ({type(e).__name__}: {e})") from None
    if theta.numel() != policy.dim or not torch.isfinite(theta).all():
        raise PolicyError(f"{path}: theta must be {policy.dim} finite numbers for {policy!r}, got {theta.numel()}")
    return policy, theta
