"""Correlation volume, its pooled level, and the windowed lookup (paper Sec. 3.2, 3.3).

``C(x_s, x_t) = ReLU(F_S(x_s) . F_T(x_t))`` over all source/target position pairs, plus
``C^1/2``, ``C`` average-pooled by 2 over the target dimensions. The lookup samples a
``(2r+1) x (2r+1)`` window around each projected position ``x'`` in both levels (bilinear,
zero outside), in feature-pixel units: the same window size covers twice the range in ``C^1/2``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


class CorrVolume:
    """All-pairs correlation between two feature maps of shape ``(B, D, H, W)``."""

    def __init__(self, feat_s: torch.Tensor, feat_t: torch.Tensor, radius: int = 4):
        B, D, H, W = feat_s.shape
        self.radius = radius
        self.shape = (B, H, W)
        fs = feat_s.flatten(2).transpose(1, 2)  # (B, HW, D)
        ft = feat_t.flatten(2)  # (B, D, HW)
        # Scaled by 1/sqrt(D) so the volume's magnitude does not grow with the feature width.
        corr = torch.relu(torch.bmm(fs, ft) / D**0.5)  # (B, HW_s, HW_t)
        # Stored fp32 even under bf16 autocast: the lookup blends neighbours with fp32 weights.
        corr = corr.float().reshape(B * H * W, 1, H, W)
        self.levels = [corr, F.avg_pool2d(corr, 2, stride=2)]
        # Integer taps -r .. r+1: a bilinear window of 2r+1 samples needs 2r+2 integer neighbours.
        self.taps = torch.arange(-radius, radius + 2, device=feat_s.device)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """Sample both levels around ``coords`` (fast path; equal to :meth:`lookup_reference`).

        The window's offsets are whole feature pixels, so all its samples share one pair of bilinear
        weights: gather the ``(2r+2)^2`` integer neighbours once, then blend them along x and y.
        Positions and weights stay fp32 even when the volume is bf16.

        Args:
            coords: ``(B, 2, H, W)`` projected target positions ``x'`` (x, y) in feature pixels
                of the finest level, one per source position.
        Returns:
            ``(B, 2 * (2r+1)^2, H, W)`` correlation slices, finest level first, window row-major (dy, dx).
        """
        B, H, W = self.shape
        n = B * H * W
        k = self.taps.numel()
        centre = coords.permute(0, 2, 3, 1).reshape(n, 2).float()
        out = []
        for i, corr in enumerate(self.levels):
            h, w = corr.shape[-2:]
            pos = (centre + 0.5) / 2**i - 0.5  # pixel-centre frame of level i
            base = torch.floor(pos)
            frac = pos - base
            base = base.long()
            xs = base[:, 0:1] + self.taps  # (n, k)
            ys = base[:, 1:2] + self.taps
            inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
            idx = ys.clamp(0, h - 1)[:, :, None] * w + xs.clamp(0, w - 1)[:, None, :]
            g = torch.gather(corr.view(n, h * w), 1, idx.view(n, k * k)).view(n, k, k)
            g = g * inside.to(g.dtype)  # zeros outside the target, as grid_sample's zero padding
            fx, fy = frac[:, 0, None, None], frac[:, 1, None, None]
            gx = g[:, :, :-1] * (1 - fx) + g[:, :, 1:] * fx  # (n, k, k-1)
            win = gx[:, :-1] * (1 - fy) + gx[:, 1:] * fy  # (n, k-1, k-1)
            out.append(win.reshape(B, H, W, (k - 1) ** 2))
        # A (B, H, W, C) tensor seen as (B, C, H, W): channels-last, what the GMA's convolutions want.
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2)

    def lookup_reference(self, coords: torch.Tensor) -> torch.Tensor:
        """The same as :meth:`lookup` through ``grid_sample`` (slower; kept as the test oracle).

        Args:
            coords: ``(B, 2, H, W)`` projected target positions ``x'`` (x, y) in feature pixels
                of the finest level, one per source position.
        Returns:
            ``(B, 2 * (2r+1)^2, H, W)`` correlation slices, finest level first.
        """
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 1, 1, 2).float()
        out = []
        r = torch.arange(-self.radius, self.radius + 1, device=coords.device, dtype=torch.float32)
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        offsets = torch.stack([dx, dy], dim=-1).view(1, r.numel(), r.numel(), 2)
        for i, corr in enumerate(self.levels):
            h, w = corr.shape[-2:]
            # Pixel centre convention: level i has position (x + 0.5) / 2^i - 0.5.
            pos = (centre + 0.5) / 2**i - 0.5 + offsets
            gx = 2.0 * pos[..., 0] / max(w - 1, 1) - 1.0
            gy = 2.0 * pos[..., 1] / max(h - 1, 1) - 1.0
            grid = torch.stack([gx, gy], dim=-1)
            s = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            out.append(s.view(B, H, W, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()
