"""A small CPU-friendly convolutional backbone and FPN, shared by all cameras.

Input (B*N, 3, H, W) floats in [0, 1]; output four levels at strides 4, 8, 16, 32, each
(B*N, C, H/s, W/s) with C = embed_dim. At the default 64 x 128 image: 16x32, 8x16, 4x8, 2x4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception.partition import cached_on_parameters

# Per-channel normalisation of RGB in [0, 1] (ImageNet statistics are as good as any here).
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _folded_conv_bn(owner: nn.Module, conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Inference: the bias-free conv followed by the eval-mode batch norm as one conv's (weight,
    bias), cached until a parameter or running statistic changes (one pass over the feature map
    fewer; equal up to float rounding)."""

    def build():
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        return conv.weight * scale.view(-1, 1, 1, 1), bn.bias - bn.running_mean * scale

    # num_batches_tracked: a train-mode forward updates the running statistics without bumping
    # their versions; its counter's add_ does.
    return cached_on_parameters(owner, "folded_conv_bn", (conv.weight, bn.weight, bn.bias, bn.running_mean,
                                                          bn.running_var, bn.num_batches_tracked), build)


def _folding(module: nn.Module, bn: nn.BatchNorm2d) -> bool:
    """Fold only where the batch norm itself uses its running statistics (eval mode, tracked, affine)."""
    return (not module.training and not bn.training and not torch.is_grad_enabled()
            and bn.affine and bn.track_running_stats)


class _ConvBN(nn.Sequential):
    """3x3 conv (no bias), batch norm, ReLU; children as an nn.Sequential's (checkpoint keys 0.*, 1.*)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not _folding(self, self[1]):
            return super().forward(x)
        conv = self[0]
        weight, bias = _folded_conv_bn(self, conv, self[1])
        return F.relu(F.conv2d(x, weight, bias, conv.stride, conv.padding))


class _Block(nn.Module):
    """Downsampling conv followed by a residual depthwise-separable conv."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.down = _ConvBN(cin, cout, 2)
        self.dw = nn.Conv2d(cout, cout, 3, 1, 1, groups=cout, bias=False)
        self.pw = nn.Conv2d(cout, cout, 1, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        if _folding(self, self.bn):
            weight, bias = _folded_conv_bn(self, self.pw, self.bn)
            return F.relu(x + F.conv2d(self.dw(x), weight, bias))
        return F.relu(x + self.bn(self.pw(self.dw(x))))


class Backbone(nn.Module):
    """Stem (stride 2) + four stages (strides 4, 8, 16, 32) + FPN to `embed_dim` channels."""

    def __init__(self, *, channels: tuple[int, ...], embed_dim: int) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = channels
        self.stem = _ConvBN(3, c0, 2)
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
        # Normalise in contiguous NCHW: broadcasting 3 channel constants over channels-last strides
        # (what inference passes: a permuted HWC image) is ~7x slower on this CPU, 3.5 ms of a frame.
        # The stem then gets the caller's layout back, so the convolutions and every value are
        # unchanged; channels-last convolutions are also the faster ones here (13 vs 16 ms).
        channels_last = not images.is_contiguous() and images.is_contiguous(memory_format=torch.channels_last)
        x = (images.contiguous() - self.mean) / self.std
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        lat = [lateral(f) for lateral, f in zip(self.lateral, feats)]
        for i in range(len(lat) - 2, -1, -1):  # top-down pathway
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        return [out(x) for out, x in zip(self.output, lat)]
