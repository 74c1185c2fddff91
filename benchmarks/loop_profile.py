"""Where an online-loop run spends its time: each phase's seconds and share, from runs' ``profile.json`` (issue 37).

    python scripts/train_agent.py --task walker-walk --env-steps 100000 --threads 1 --rerun off --out RUN ...
    python benchmarks/loop_profile.py RUN [RUN ...] --json benchmarks/loop-profile/profile.json

The loop (``world_model.online.OnlineLoop``) sums the seconds of each phase into ``RUN/profile.json`` after every
episode: the random seed episodes (``seed_env``, ``seed_policy``), the training episodes' environment steps and
planning (``train_env``, ``train_planning``), the model updates (``updates``) and the held-out check before them,
the evaluation episodes (``eval_env``, ``eval_planning``) and writing files (the episode, the curve and its plot,
the checkpoint). Their sum falls short of the run's wall time by the loop's own bookkeeping, startup included;
the JSON gives that remainder as ``other``. Each run's curve and training flags (its checkpoint) are named.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

from data import atomic
from world_model import cli as _cli


def profile(run: Path) -> dict[str, Any]:
    """One run's phases, shares and settings."""
    import torch

    found = json.loads((run / "profile.json").read_text())
    seconds = dict(found["seconds"])
    seconds["other"] = max(0.0, float(found["wall_s"]) - sum(seconds.values()))
    total = sum(seconds.values())
    ckpt = torch.load(run / "latest.pt", map_location="cpu", weights_only=False)
    train = ckpt.get("train_config") or {}
    extra = ckpt.get("extra") or {}
    return {
        "run": str(run), "task": ckpt["spec"]["task"], "action_repeat": ckpt["spec"]["action_repeat"],
        "env_steps": found["env_steps"], "episodes": found["episodes"], "updates": found["updates"],
        "wall_s": found["wall_s"], "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "share": {k: round(v / total, 4) for k, v in seconds.items()},
        "updates_per_s_in_updates": found["updates"] / seconds["updates"] if seconds.get("updates") else None,
        "preset": extra.get("preset"), "horizon": extra.get("horizon"), "plan_options": extra.get("plan_options"),
        "value_head": bool((ckpt.get("model_config") or {}).get("value")),
        "value_expectile": train.get("value_expectile"), "free_nats_mode": train.get("free_nats_mode"),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = _cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", type=Path, nargs="+", help="train_agent OUT folders")
    p.add_argument("--json", type=Path, required=True, help="where the table goes (written atomically)")
    args = p.parse_args(argv)
    for run in args.runs:
        if not (run / "profile.json").is_file() or not (run / "latest.pt").is_file():
            raise _cli.UsageError(f"{run}: no profile.json and latest.pt; give a train_agent OUT folder")
    _cli.check_out(args.json.parent, "--json", args.json)
    from world_model.learned import ckernels

    rows = [profile(run) for run in args.runs]
    command = "python benchmarks/loop_profile.py " + " ".join(sys.argv[1:] if argv is None else argv)
    atomic.write_json(args.json, {"runs": rows, "cpu": ckernels.cpu_model(), "cpu_simd": ckernels.simd_flags(),
                                  "loadavg": os.getloadavg(), "command": command})  # fmt: skip
    for r in rows:
        top = sorted(r["share"].items(), key=lambda kv: -kv[1])
        print(f"{r['task']} ({r['env_steps']} env steps, {r['wall_s']:.0f} s): "
              + ", ".join(f"{k} {v:.1%}" for k, v in top if v >= 0.005))
    return 0


if __name__ == "__main__":
    _cli.run_main(main)
