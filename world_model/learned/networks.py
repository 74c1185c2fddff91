"""Encoders, decoders and heads of the RSSM: MLPs for proprio vectors, the World Models conv stack for pixels.

All modules map over arbitrary leading dimensions (``[*B, in] -> [*B, out]``, images
``[*B, 3, 64, 64]``), so the same network serves one step ``[B, ...]`` and sequences ``[B, L, ...]``.
Pixel preprocessing (5-bit depth, scaled to [-0.5, 0.5]) lives here too, next to the conv stack
that expects it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

#: Pixel observations are quantized to this many bits of depth, as in PlaNet.
PIXEL_BITS = 5
#: The conv stack's input and output size (height, width, channels), fixed by its kernel/stride plan.
PIXEL_SHAPE = (64, 64, 3)


def mlp(inputs: int, hidden: int, layers: int, outputs: int) -> nn.Sequential:
    """``layers`` ELU hidden layers of width ``hidden`` then a linear output layer."""
    mods: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ELU()]
        width = hidden
    mods.append(nn.Linear(width, outputs))
    return nn.Sequential(*mods)


class MLPEncoder(nn.Module):
    """Proprio vector ``[*B, obs_dim]`` (normalized) -> embedding ``[*B, embed]``."""

    def __init__(self, obs_dim: int, embed: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.out_dim = embed
        self.net = mlp(obs_dim, hidden, layers, embed)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class MLPDecoder(nn.Module):
    """Latent features ``[*B, feat]`` -> mean of the normalized proprio vector ``[*B, obs_dim]``."""

    def __init__(self, feat: int, obs_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.net = mlp(feat, hidden, layers, obs_dim)

    def forward(self, feat: Tensor) -> Tensor:
        return self.net(feat)


class ConvEncoder(nn.Module):
    """Image ``[*B, 3, 64, 64]`` in [-0.5, 0.5] -> embedding ``[*B, 32 * depth]`` (1024 at depth 32).

    Four k=4, s=2 ReLU convolutions with depth·(1, 2, 4, 8) channels: 64 -> 31 -> 14 -> 6 -> 2.
    """

    def __init__(self, depth: int = 32) -> None:
        super().__init__()
        chans = [3, depth, 2 * depth, 4 * depth, 8 * depth]
        mods: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:], strict=True):
            mods += [nn.Conv2d(cin, cout, 4, stride=2), nn.ReLU()]
        self.net = nn.Sequential(*mods)
        self.out_dim = 32 * depth

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-3]
        assert tuple(x.shape[-3:]) == (3, 64, 64), f"ConvEncoder expects [*B, 3, 64, 64], got {list(x.shape)}"
        y = self.net(x.reshape(-1, 3, 64, 64))
        return y.reshape(*lead, self.out_dim)


class ConvDecoder(nn.Module):
    """Latent features ``[*B, feat]`` -> image mean ``[*B, 3, 64, 64]`` in [-0.5, 0.5] space.

    Dense to 32·depth, seen as a 1×1 map, then ReLU deconvolutions with depth·(4, 2, 1) and 3
    channels, kernels 5, 5, 6, 6, stride 2: 1 -> 5 -> 13 -> 30 -> 64.
    """

    def __init__(self, feat: int, depth: int = 32) -> None:
        super().__init__()
        self.bottleneck = 32 * depth
        self.dense = nn.Linear(feat, self.bottleneck)
        chans = [self.bottleneck, 4 * depth, 2 * depth, depth]
        mods: list[nn.Module] = []
        for cin, cout, k in zip(chans[:-1], chans[1:], (5, 5, 6), strict=True):
            mods += [nn.ConvTranspose2d(cin, cout, k, stride=2), nn.ReLU()]
        mods.append(nn.ConvTranspose2d(depth, 3, 6, stride=2))
        self.net = nn.Sequential(*mods)

    def forward(self, feat: Tensor) -> Tensor:
        lead = feat.shape[:-1]
        x = self.dense(feat).reshape(-1, self.bottleneck, 1, 1)
        return self.net(x).reshape(*lead, 3, 64, 64)


def preprocess_pixels(frames: Tensor, generator: torch.Generator | None = None, dequantize: bool = False) -> Tensor:
    """uint8 frames ``[*B, 64, 64, 3]`` -> float ``[*B, 3, 64, 64]`` at 5-bit depth in [-0.5, 0.5).

    With ``dequantize`` uniform noise of one quantization bin is added (training), so the decoder's
    Gaussian likelihood sees a continuous target rather than 32 spikes.
    """
    assert tuple(frames.shape[-3:]) == PIXEL_SHAPE, f"pixels must be [*B, 64, 64, 3], got {list(frames.shape)}"
    bins = 2**PIXEL_BITS
    x = torch.floor(frames.to(torch.float32) / 2 ** (8 - PIXEL_BITS)) / bins - 0.5
    if dequantize:
        x = x + torch.rand(x.shape, generator=generator, device=x.device, dtype=x.dtype) / bins
    return x.movedim(-1, -3)


def postprocess_pixels(x: Tensor) -> Tensor:
    """Decoded float images ``[*B, 3, 64, 64]`` in [-0.5, 0.5] -> uint8 frames ``[*B, 64, 64, 3]`` for display."""
    return ((x.movedim(-3, -1) + 0.5).clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
