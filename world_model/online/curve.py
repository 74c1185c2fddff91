"""The online loop's learning curve: ``curve.csv`` (a row per episode), ``curve.png`` (returns against env steps)."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from data import atomic

CURVE = "curve.csv"
COLUMNS = ("env_steps", "episodes", "train_return", "eval_return", "loss", "val_reward_mse_openloop", "wall_s")


def read_curve(path: Path) -> list[dict[str, str]]:
    """The rows of a ``curve.csv`` (empty if there is none)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_curve(out: Path, rows: list[dict[str, Any]]) -> None:
    """OUT/curve.csv (atomically) and OUT/curve.png, returns against env steps."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) in (None, "") else row[k]) for k in COLUMNS})
    atomic.write_text(out / CURVE, buf.getvalue())

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    for key, style in (("train_return", "o-"), ("eval_return", "s-")):
        pts = [(float(r["env_steps"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
        if pts:
            ax.plot(*zip(*pts, strict=True), style, ms=3, label=key.replace("_", " "))
    ax.set_xlabel("env steps")
    ax.set_ylabel("return")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    plt.close(fig)
    atomic.write_bytes(out / "curve.png", png.getvalue())
