"""Direct, slow builds that the fast library code is tested against."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def lookup_reference(volume, coords: torch.Tensor) -> torch.Tensor:
    """``volume.lookup(coords)`` (a :class:`CorrVolume`) through ``grid_sample``.

    Args:
        coords: ``(B, 2, H, W)`` projected target positions ``x'`` (x, y) in feature pixels
            of the finest level, one per source position.
    Returns:
        ``(B, 2 * (2r+1)^2, H, W)`` correlation slices, finest level first.
    """
    B, H, W = volume.shape
    centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 1, 1, 2).float()
    out = []
    r = torch.arange(-volume.radius, volume.radius + 1, device=coords.device, dtype=torch.float32)
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    offsets = torch.stack([dx, dy], dim=-1).view(1, r.numel(), r.numel(), 2)
    for i, level in enumerate(volume.levels):
        corr = level.data.float()
        h, w = level.h, level.w
        # Pixel centre convention: level i has position (x + 0.5) / 2^i - 0.5.
        pos = (centre + 0.5) / 2**i - 0.5 + offsets
        gx = 2.0 * pos[..., 0] / max(w - 1, 1) - 1.0
        gy = 2.0 * pos[..., 1] / max(h - 1, 1) - 1.0
        grid = torch.stack([gx, gy], dim=-1)
        s = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        out.append(s.view(B, H, W, -1))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()


def band_regions_reference(feat_s: torch.Tensor, feat_t: torch.Tensor, margin: int, tile: int) -> torch.Tensor:
    """``(B*H*W, 1, L, L)``, ``L = tile + 2 margin``: each source pixel's ReLU correlation with its tile's
    target region (``BandCorrVolume``), by one index_select and one batched GEMM (a matrix per source tile).
    What :func:`band_levels` must equal, values and gradients."""
    B, D, H, W = feat_s.shape
    T, m = tile, margin // tile  # the region is (2m+1) x (2m+1) target tiles around the source tile
    Hp, Wp = -(-H // T) * T, -(-W // T) * T  # padded to whole tiles
    ny, nx = Hp // T, Wp // T
    L = T + 2 * margin
    fs = F.pad(feat_s, (0, Wp - W, 0, Hp - H))
    ft = F.pad(feat_t, (margin, Wp - W + margin, margin, Hp - H + margin))  # zeros beyond the image
    # Tiles: (B, D, ny, T, nx, T) -> (B*ny*nx, T*T, D) source, (B, ny+2m, nx+2m, D, T*T) target.
    fs = fs.view(B, D, ny, T, nx, T).permute(0, 2, 4, 3, 5, 1).reshape(B * ny * nx, T * T, D) * D**-0.5
    ft = ft.view(B, D, ny + 2 * m, T, nx + 2 * m, T).permute(0, 2, 4, 1, 3, 5)
    ft = ft.reshape(B, (ny + 2 * m) * (nx + 2 * m), D, T * T)
    # Each source tile's (2m+1)^2 target tiles, picked by one index_select (its backward is one
    # index_add, where slicing per offset would add up (2m+1)^2 full-size gradients).
    gy, gx = torch.meshgrid(torch.arange(ny, device=fs.device), torch.arange(nx, device=fs.device), indexing="ij")
    oa, ob = torch.meshgrid(torch.arange(2 * m + 1, device=fs.device), torch.arange(2 * m + 1, device=fs.device),
                            indexing="ij")
    pick = ((gy.reshape(-1, 1) + oa.reshape(1, -1)) * (nx + 2 * m) + gx.reshape(-1, 1) + ob.reshape(1, -1))
    nb = ft.index_select(1, pick.reshape(-1)).view(B, ny * nx, (2 * m + 1) ** 2, D, T * T)
    nb = nb.transpose(2, 3).reshape(B * ny * nx, D, (2 * m + 1) ** 2 * T * T)
    corr = torch.relu(torch.bmm(fs, nb)).view(B * ny * nx, T * T, (2 * m + 1) ** 2, T * T)
    # -> (B, ny, Ty, nx, Tx, L, L): one L x L region per source pixel, row-major pixel order.
    corr = corr.view(B, ny, nx, T, T, 2 * m + 1, 2 * m + 1, T, T).permute(0, 1, 3, 2, 4, 5, 7, 6, 8)
    corr = corr.reshape(B, Hp, Wp, L, L)[:, :H, :W].reshape(B * H * W, 1, L, L)
    return corr
