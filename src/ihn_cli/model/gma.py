"""Global motion aggregators (paper Sec. 3.3, Fig. 2c).

GMA: basic units of 3x3 conv + GroupNorm + ReLU + stride-2 max-pool, repeated until the map is
2x2, then a 1x1 conv to the ``(2, 2, 2)`` residual corner displacement.

GMA-mov: a conv block encodes the local motion ``L``; the same basic units reduce it to a 2x2
global-motion map; an up path with skip connections turns that back into a sigmoid inlier mask
``M`` at the size of ``L``; ``M * L`` goes through the *same* basic units to the displacement.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def conv_gn(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(max(cout // 16, 1), cout))


def conv_gn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(*conv_gn(cin, cout), nn.ReLU(inplace=True))


def _head_disp(head: nn.Conv2d, g: torch.Tensor) -> torch.Tensor:
    """The 1x1 ``head`` on the ``(B, C, 2, 2)`` map -> ``(B, 4, 2)`` displacement of TL, TR, BR, BL.

    Computed as one small matrix product over the four positions (the same maths as the
    convolution, which costs several times more as a call on a 2x2 map).
    """
    w = head.weight
    y = F.linear(g.permute(0, 2, 3, 1), w.view(w.shape[0], -1), head.bias)  # (B, 2, 2, dx/dy): TL TR / BL BR
    return y.reshape(g.shape[0], 4, 2)[:, [0, 1, 3, 2]]


class GMA(nn.Module):
    """``(B, cin, S, S)`` -> residual displacement ``(B, 4, 2)`` (and ``None`` for the mask)."""

    def __init__(self, cin: int, width: int, size: int):
        super().__init__()
        n_units = int(math.log2(size // 2))
        self.units = nn.ModuleList(
            # The basic unit's ReLU after its pool: the two commute, and the pooled map is 4x smaller.
            nn.Sequential(conv_gn(cin if i == 0 else width, width), nn.MaxPool2d(2), nn.ReLU(inplace=True))
            for i in range(n_units)
        )
        self.head = nn.Conv2d(width, 2, 1)
        # Start near the identity: the first iterations then refine instead of jumping.
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)

    def reduce(self, x: torch.Tensor, keep: bool = False):
        skips = []
        for unit in self.units:
            x = unit(x)
            skips.append(x)
        return (x, skips) if keep else x

    def forward(self, x: torch.Tensor):
        return _head_disp(self.head, self.reduce(x)), None


class GMAMov(GMA):
    """GMA-mov: ``(B, cin, S, S)`` -> ``(disp (B, 4, 2), mask (B, 1, S, S))``."""

    def __init__(self, cin: int, width: int, size: int):
        super().__init__(width, width, size)
        self.local = conv_gn_relu(cin, width)
        half = max(width // 2, 16)
        # Up path: from the 2x2 global map back to S x S, each step joined with the skip of its size.
        n_up = len(self.units)
        self.up = nn.ModuleList(conv_gn_relu((width if i == 0 else half) + width, half) for i in range(n_up))
        self.mask_head = nn.Conv2d(half, 1, 1)

    def forward(self, x: torch.Tensor):
        local = self.local(x)
        g, skips = self.reduce(local, keep=True)
        # skips[-1] is g itself (2x2); join at 4x4 ... S x S with the maps of those sizes.
        joins = skips[-2::-1] + [local]
        y = g
        for up, skip in zip(self.up, joins):
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = up(torch.cat([y, skip], dim=1))
        mask = torch.sigmoid(self.mask_head(y))
        disp = _head_disp(self.head, self.reduce(local * mask))
        return disp, mask
