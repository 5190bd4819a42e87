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
        corr = corr.reshape(B * H * W, 1, H, W)
        self.levels = [corr, F.avg_pool2d(corr, 2, stride=2)]
        r = torch.arange(-radius, radius + 1, device=feat_s.device, dtype=torch.float32)
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        self.offsets = torch.stack([dx, dy], dim=-1).view(1, 2 * radius + 1, 2 * radius + 1, 2)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """Sample both levels around ``coords``.

        Args:
            coords: ``(B, 2, H, W)`` projected target positions ``x'`` (x, y) in feature pixels
                of the finest level, one per source position.
        Returns:
            ``(B, 2 * (2r+1)^2, H, W)`` correlation slices, finest level first.
        """
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 1, 1, 2).float()
        out = []
        for i, corr in enumerate(self.levels):
            h, w = corr.shape[-2:]
            # Pixel centre convention: level i has position (x + 0.5) / 2^i - 0.5.
            pos = (centre + 0.5) / 2**i - 0.5 + self.offsets
            gx = 2.0 * pos[..., 0] / max(w - 1, 1) - 1.0
            gy = 2.0 * pos[..., 1] / max(h - 1, 1) - 1.0
            grid = torch.stack([gx, gy], dim=-1).to(corr.dtype)
            s = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            out.append(s.view(B, H, W, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()
