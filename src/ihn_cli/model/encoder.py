"""Siamese feature encoder (paper Sec. 3.1).

A 7x7 convolutional block (conv, instance norm, ReLU), then ``q = 2`` basic units (a stride-2
max-pool and two residual blocks each), then a linear 1x1 projection to ``D`` channels:
1/4-resolution features. The 2-scale model also projects the output of the first (shared) unit:
1/2-resolution features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class InstanceNorm(nn.Module):
    """Instance normalisation without parameters (per image, per channel).

    Computed by one of two kernels with the same maths: on channels-last CPU tensors
    ``group_norm`` (one group per channel) is ~10x faster forward, ``instance_norm`` several
    times faster backward. So inference takes the first, training the second.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # An exported graph takes instance_norm too: one InstanceNormalization op (group_norm
        # exports as reshapes around it and a multiply-add by ones and zeros).
        if (x.requires_grad and torch.is_grad_enabled()) or torch.compiler.is_exporting():
            return F.instance_norm(x, eps=1e-5)
        return F.group_norm(x, x.shape[1], eps=1e-5)


class MaxPool2x2(nn.Module):
    """2x2 max-pool, stride 2 (``F.max_pool2d``'s maths, odd edges dropped).

    In inference, as the maximum of strided views: on the encoder's large channels-last maps about
    2x faster than ``max_pool2d`` (which also computes argmax indices); training keeps the latter.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # An exported graph takes max_pool2d too: one MaxPool op, where the strided views are slice copies.
        if (torch.is_grad_enabled() and x.requires_grad) or torch.compiler.is_exporting():
            return F.max_pool2d(x, 2)
        h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2
        x = x[..., :h, :w]
        rows = torch.maximum(x[..., 0::2, :], x[..., 1::2, :])
        return torch.maximum(rows[..., 0::2], rows[..., 1::2])


class ResidualBlock(nn.Module):
    """Two 3x3 conv + instance norm + ReLU, with a 1x1 shortcut when the width changes."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        # Instance norm: the two images of a pair are normalised alike whatever the batch size.
        self.norm1 = InstanceNorm()
        self.norm2 = InstanceNorm()
        self.skip = None if cin == cout else nn.Conv2d(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu_(self.norm1(self.conv1(x)))  # in place: the norm's output has no other use
        y = self.norm2(self.conv2(y))
        return torch.relu_(y.add_(x if self.skip is None else self.skip(x)))


class BasicUnit(nn.Sequential):
    """Stride-2 max-pool followed by two residual blocks."""

    def __init__(self, cin: int, cout: int):
        super().__init__(MaxPool2x2(), ResidualBlock(cin, cout), ResidualBlock(cout, cout))


class Encoder(nn.Module):
    """Features of one image.

    Input ``(B, 3, H, W)`` RGB in [0, 1]. ``forward`` returns ``(feat_q, feat_h)``:
    ``feat_q`` of shape ``(B, dim, H/4, W/4)`` and, when ``half=True``, ``feat_h`` of shape
    ``(B, dim, H/2, W/2)`` (else None).
    """

    def __init__(self, dim: int = 256, widths=(64, 64, 128), half: bool = False):
        super().__init__()
        c0, c1, c2 = widths
        # The stem's ReLU is applied after unit1's max-pool (see forward).
        self.stem = nn.Sequential(nn.Conv2d(3, c0, 7, padding=3), InstanceNorm())
        self.unit1 = BasicUnit(c0, c1)  # shared by both scales
        self.unit2 = BasicUnit(c1, c2)
        self.proj_q = nn.Conv2d(c2, dim, 1)
        self.proj_h = nn.Conv2d(c1, dim, 1) if half else None

    def forward(self, img: torch.Tensor, quarter: bool = True, half: bool = False):
        pool, block1, block2 = self.unit1
        # ReLU after the pool, not before: the two commute and the pooled map is 4x smaller.
        x = block2(block1(torch.relu_(pool(self.stem(img * 2.0 - 1.0)))))
        feat_h = self.proj_h(x) if half and self.proj_h is not None else None
        feat_q = self.proj_q(self.unit2(x)) if quarter else None
        return feat_q, feat_h
