"""An episode's frames as an animated GIF (Pillow, which matplotlib installs), within a size limit."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from data import atomic

#: run-mpc's ``--video`` files stay below this (the repository ships one per task).
MAX_BYTES = 2_000_000
#: Colours of the shared palette.
COLORS = 64


def encode_gif(frames: Sequence[np.ndarray], fps: float) -> bytes:
    """``frames`` (uint8 ``[H, W, 3]`` each) at ``fps`` as GIF bytes, looping."""
    from PIL import Image

    if not frames:
        raise ValueError("a video needs at least one frame")
    arrays = [np.asarray(f, dtype=np.uint8) for f in frames]
    # One palette for the whole video, from a strip of frames across it, and no dithering: scenes keep
    # their colours, so this is a third of the size of per-frame palettes and encodes ~40× faster.
    strip = Image.fromarray(np.concatenate(arrays[:: max(1, len(arrays) // 8)], axis=1))
    palette = strip.quantize(COLORS, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(a).quantize(palette=palette, dither=Image.Dither.NONE) for a in arrays]
    out = io.BytesIO()
    duration = max(20, round(1000 / fps))  # ms per frame; GIF players round below 20 ms up
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0)
    return out.getvalue()


def write_gif(path: Path, frames: Sequence[np.ndarray], fps: float, max_bytes: int = MAX_BYTES) -> dict[str, float]:
    """Write ``frames`` to ``path`` atomically, dropping every other frame (and doubling each one's duration,
    so the video keeps its real-time speed) until it fits in ``max_bytes``. Returns what was written."""
    frames, stride = list(frames), 1
    while True:
        data = encode_gif(frames[::stride], fps / stride)
        if len(data) <= max_bytes or len(frames[::stride]) <= 2:
            break
        stride *= 2
    if len(data) > max_bytes:
        raise ValueError(f"{path}: even {len(frames[::stride])} frames take {len(data)} bytes (> {max_bytes})")
    atomic.write_bytes(path, data)
    return {"frames": len(frames[::stride]), "stride": stride, "fps": fps / stride, "bytes": len(data)}
