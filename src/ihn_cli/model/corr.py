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
        self.levels = [Level(corr), Level(F.avg_pool2d(corr, 2, stride=2))]
        # Integer taps -r .. r+1: a bilinear window of 2r+1 samples needs 2r+2 integer neighbours.
        self.taps = torch.arange(-radius, radius + 2, device=feat_s.device)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """Sample both levels around ``coords`` (fast path; equal to :meth:`lookup_reference`).

        Args:
            coords: ``(B, 2, H, W)`` projected target positions ``x'`` (x, y) in feature pixels
                of the finest level, one per source position.
        Returns:
            ``(B, 2 * (2r+1)^2, H, W)`` correlation slices, finest level first, window row-major (dy, dx).
        """
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 2).float()
        out = []
        for i, corr in enumerate(self.levels):
            pos = (centre + 0.5) / 2**i - 0.5  # pixel-centre frame of level i
            out.append(sample_windows(corr, corr.h, corr.w, pos, self.taps))
        # A (B, H, W, C) tensor seen as (B, C, H, W): channels-last, what the GMA's convolutions want.
        return torch.cat(out, dim=-1).view(B, H, W, -1).permute(0, 3, 1, 2)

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
        for i, level in enumerate(self.levels):
            corr = level.data.view(-1, 1, level.h, level.w)
            h, w = level.h, level.w
            # Pixel centre convention: level i has position (x + 0.5) / 2^i - 0.5.
            pos = (centre + 0.5) / 2**i - 0.5 + offsets
            gx = 2.0 * pos[..., 0] / max(w - 1, 1) - 1.0
            gy = 2.0 * pos[..., 1] / max(h - 1, 1) - 1.0
            grid = torch.stack([gx, gy], dim=-1)
            s = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            out.append(s.view(B, H, W, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()


class _Source(torch.autograd.Function):
    """Links a volume to its :class:`Level`: backward hands on the gradient the lookups accumulated."""

    @staticmethod
    def forward(ctx, vol, level):
        ctx.level = level
        return vol.new_zeros(())

    @staticmethod
    def backward(ctx, _):
        grad, ctx.level.grad = ctx.level.grad, None
        return grad, None


class _Gather(torch.autograd.Function):
    """``gather(vol, 1, idx)`` whose backward scatter-adds into the level's one shared gradient."""

    @staticmethod
    def forward(ctx, token, level, idx):
        ctx.level = level
        ctx.save_for_backward(idx)
        return torch.gather(level.vol, 1, idx)

    @staticmethod
    def backward(ctx, grad_out):
        (idx,) = ctx.saved_tensors
        level = ctx.level
        if level.grad is None:
            level.grad = torch.zeros_like(level.vol)
        level.grad.scatter_add_(1, idx, grad_out.to(level.grad.dtype))
        return grad_out.new_zeros(()), None, None


class Level:
    """One level of a correlation volume, ``(n, 1, h, w)`` stored as ``(n, h*w)``, read by gathers.

    In training every iteration's lookup reads the level; autograd's own gather backward would fill a
    zero gradient of the whole volume per lookup and then add them up (most of a 2-scale training
    step). Here the lookups scatter into one shared buffer that is handed back once.
    """

    def __init__(self, corr: torch.Tensor):
        self.h, self.w = corr.shape[-2:]
        flat = corr.reshape(corr.shape[0], self.h * self.w)
        self.data = flat  # differentiable as usual (the reference lookup reads this)
        self.vol, self.grad, self.token = flat, None, None
        if torch.is_grad_enabled() and flat.requires_grad:
            self.vol = flat.detach()
            self.token = _Source.apply(flat, self)

    def gather(self, idx: torch.Tensor) -> torch.Tensor:
        if self.token is None:
            return torch.gather(self.vol, 1, idx)
        return _Gather.apply(self.token, self, idx)


def sample_windows(vol, h: int, w: int, pos: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Bilinear ``(2r+1)^2`` windows around ``pos`` in per-row maps, zero outside the map.

    The window's offsets are whole pixels, so all its samples share one pair of bilinear weights:
    gather the ``(2r+2)^2`` integer neighbours once, then blend them along x and y. Positions and
    weights stay fp32 even when the volume is bf16.

    Args:
        vol: a :class:`Level` (or an ``(n, h*w)`` tensor): one ``h x w`` map per row (e.g. one source
            position's correlations).
        pos: ``(n, 2)`` window centres (x, y) in each map's pixel-centre frame.
        taps: ``(2r+2,)`` integer offsets ``-r .. r+1``.
    Returns:
        ``(n, (2r+1)^2)`` samples, row-major (dy, dx).
    """
    n, k = pos.shape[0], taps.numel()
    base = torch.floor(pos)
    frac = pos - base
    base = base.long()
    xs = base[:, 0:1] + taps  # (n, k)
    ys = base[:, 1:2] + taps
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
    idx = ys.clamp(0, h - 1)[:, :, None] * w + xs.clamp(0, w - 1)[:, None, :]
    idx = idx.view(n, k * k)
    g = (vol.gather(idx) if isinstance(vol, Level) else torch.gather(vol, 1, idx)).view(n, k, k)
    g = g * inside.to(g.dtype)  # zeros outside the map, as grid_sample's zero padding
    fx, fy = frac[:, 0, None, None], frac[:, 1, None, None]
    gx = g[:, :, :-1] * (1 - fx) + g[:, :, 1:] * fx  # (n, k, k-1)
    win = gx[:, :-1] * (1 - fy) + gx[:, 1:] * fy  # (n, k-1, k-1)
    return win.reshape(n, (k - 1) ** 2)


class BandCorrVolume:
    """The correlation volume restricted to a band: target positions within ``margin`` of the source.

    For the 1/2-scale of the 2-scale IHN, whose target is already warped by the first scale's ``H_1``
    so that the residual motion is a few feature pixels. The source is cut into ``tile x tile``
    blocks; each block is correlated with its target region grown by ``margin`` on every side (one
    small matrix product per pair of tiles instead of all pairs: (tile + 2 margin)^2 / (H W) of the
    work and memory). Samples outside the region read as zero, like samples outside the image. Where every
    window tap lies inside the band (for ``margin`` 16: residual within about -6..+4 feature px),
    :meth:`lookup` equals :class:`CorrVolume`'s.
    """

    def __init__(self, feat_s: torch.Tensor, feat_t: torch.Tensor, radius: int = 4, margin: int = 16,
                 tile: int = 8):
        if tile % 2 or margin % tile:
            raise ValueError("tile must be even and margin a multiple of it (the pooled cells must align)")
        B, D, H, W = feat_s.shape
        self.radius, self.margin, self.tile = radius, margin, tile
        self.shape = (B, H, W)
        T, m = tile, margin // tile  # the region is (2m+1) x (2m+1) target tiles around the source tile
        Hp, Wp = -(-H // T) * T, -(-W // T) * T  # padded to whole tiles
        ny, nx = Hp // T, Wp // T
        L = T + 2 * margin
        fs = F.pad(feat_s, (0, Wp - W, 0, Hp - H))
        ft = F.pad(feat_t, (margin, Wp - W + margin, margin, Hp - H + margin))  # zeros beyond the image
        # Tiles: (B, D, ny, T, nx, T) -> (B*ny*nx, T*T, D) source, (B, ny+2m, nx+2m, D, T*T) target.
        fs = fs.view(B, D, ny, T, nx, T).permute(0, 2, 4, 3, 5, 1).reshape(B * ny * nx, T * T, D)
        ft = ft.view(B, D, ny + 2 * m, T, nx + 2 * m, T).permute(0, 2, 4, 1, 3, 5)
        ft = ft.reshape(B, ny + 2 * m, nx + 2 * m, D, T * T)
        # One batched product per tile offset (a, b) of the region: plain GEMMs, no im2col copy.
        blocks = [torch.bmm(fs, ft[:, a : a + ny, b : b + nx].reshape(B * ny * nx, D, T * T))
                  for a in range(2 * m + 1) for b in range(2 * m + 1)]
        corr = torch.relu(torch.stack(blocks, dim=2) / D**0.5).float()  # (B*ny*nx, T*T, (2m+1)^2, T*T)
        # -> (B, ny, Ty, nx, Tx, L, L): one L x L region per source pixel, row-major pixel order.
        corr = corr.view(B, ny, nx, T, T, 2 * m + 1, 2 * m + 1, T, T).permute(0, 1, 3, 2, 4, 5, 7, 6, 8)
        corr = corr.reshape(B, Hp, Wp, L, L)[:, :H, :W].reshape(B * H * W, 1, L, L)
        self.levels = [Level(corr), Level(F.avg_pool2d(corr, 2, stride=2))]
        # Each source pixel's region origin (x, y) in the finest level's target frame.
        ys, xs = torch.meshgrid(torch.arange(H, device=feat_s.device), torch.arange(W, device=feat_s.device),
                                indexing="ij")
        origin = torch.stack([xs // tile * tile - margin, ys // tile * tile - margin], dim=-1).float()
        self.origin = origin.view(1, H * W, 2).expand(B, -1, -1).reshape(B * H * W, 2)
        self.taps = torch.arange(-radius, radius + 2, device=feat_s.device)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """As :meth:`CorrVolume.lookup`: ``(B, 2, H, W)`` positions -> ``(B, 2 (2r+1)^2, H, W)``."""
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 2).float()
        out = []
        for i, corr in enumerate(self.levels):
            # Level i of the region starts at origin / 2^i (whole cells: margin and tile are even).
            pos = (centre + 0.5) / 2**i - 0.5 - self.origin / 2**i
            out.append(sample_windows(corr, corr.h, corr.w, pos, self.taps))
        return torch.cat(out, dim=-1).view(B, H, W, -1).permute(0, 3, 1, 2)
