"""A small CPU-friendly convolutional backbone and FPN, shared by all cameras.

Input (B*N, 3, H, W) floats in [0, 1]; output four levels at strides 4, 8, 16, 32, each
(B*N, C, H/s, W/s) with C = embed_dim. At the default 64 x 128 image: 16x32, 8x16, 4x8, 2x4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Per-channel normalisation of RGB in [0, 1] (ImageNet statistics are as good as any here).
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _conv_bn(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Block(nn.Module):
    """Downsampling conv followed by a residual depthwise-separable conv."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.down = _conv_bn(cin, cout, 2)
        self.dw = nn.Conv2d(cout, cout, 3, 1, 1, groups=cout, bias=False)
        self.pw = nn.Conv2d(cout, cout, 1, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        return F.relu(x + self.bn(self.pw(self.dw(x))))


class Backbone(nn.Module):
    """Stem (stride 2) + four stages (strides 4, 8, 16, 32) + FPN to `embed_dim` channels."""

    def __init__(self, *, channels: tuple[int, ...], embed_dim: int) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = channels
        self.stem = _conv_bn(3, c0, 2)
        self.stages = nn.ModuleList([_Block(c0, c1), _Block(c1, c2), _Block(c2, c3), _Block(c3, c4)])
        self.lateral = nn.ModuleList([nn.Conv2d(c, embed_dim, 1) for c in (c1, c2, c3, c4)])
        # Depthwise-separable smoothing: a dense 3x3 at stride 4 would cost more than the stages.
        self.output = nn.ModuleList([
            nn.Sequential(nn.Conv2d(embed_dim, embed_dim, 3, 1, 1, groups=embed_dim), nn.Conv2d(embed_dim, embed_dim, 1))
            for _ in range(4)
        ])
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem((images - self.mean) / self.std)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        lat = [lateral(f) for lateral, f in zip(self.lateral, feats)]
        for i in range(len(lat) - 2, -1, -1):  # top-down pathway
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        return [out(x) for out, x in zip(self.output, lat)]
