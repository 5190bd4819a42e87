"""Correlation volume, its pooled level, and the windowed lookup (paper Sec. 3.2, 3.3).

``C(x_s, x_t) = ReLU(F_S(x_s) . F_T(x_t))`` over all source/target position pairs, plus
``C^1/2``, ``C`` average-pooled by 2 over the target dimensions. The lookup samples a
``(2r+1) x (2r+1)`` window around each projected position ``x'`` in both levels (bilinear,
zero outside), in feature-pixel units: the same window size covers twice the range in ``C^1/2``.

While a graph is exported (``torch.compiler.is_exporting()``) the volumes and the lookup take the
form of :mod:`ihn_cli.model.corr_graph`: the same values, laid out for a graph runtime.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from . import corr_graph


class CorrVolume:
    """All-pairs correlation between two feature maps of shape ``(B, D, H, W)``."""

    def __init__(self, feat_s: torch.Tensor, feat_t: torch.Tensor, radius: int = 4):
        B, D, H, W = feat_s.shape
        self.radius = radius
        self.shape = (B, H, W)
        self.taps = taps(radius, feat_s.device)
        if torch.compiler.is_exporting():
            self.levels = corr_graph.all_pairs_levels(feat_s, feat_t)
            return
        # Scaled by 1/sqrt(D) so the volume's magnitude does not grow with the feature width
        # (applied to the small source map rather than the H*W times larger volume).
        fs = feat_s.flatten(2).transpose(1, 2) * D**-0.5  # (B, HW, D)
        # The target map with a one-pixel zero ring: the product then comes out with the Level's zero
        # ring already in place (ReLU(0) = 0), for ~13 % more multiply-adds instead of a padding copy.
        ft = F.pad(feat_t, (1, 1, 1, 1)).flatten(2)  # (B, D, (H+2)(W+2))
        # fp32 for the lookup's blend; converting before the ReLU makes it one in-place pass.
        ring = torch.bmm(fs, ft).float().relu_().view(B * H * W, 1, H + 2, W + 2)
        level0 = Level(ring)
        self.levels = [level0, Level(ringed(pool2(level0.data)))]

    def lookup(self, coords: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Sample both levels around ``coords`` (equal to ``grid_sample``'s bilinear sampling, tested).

        Args:
            coords: ``(B, 2, H, W)`` projected target positions ``x'`` (x, y) in feature pixels
                of the finest level, one per source position.
            out: optional ``(B, H, W, C)`` buffer, ``C >= 2 (2r+1)^2``, of any float dtype: the
                windows are written into its first channels (saves the GMA input's concatenation).
        Returns:
            ``(B, 2 * (2r+1)^2, H, W)`` correlation slices, finest level first, window row-major (dy, dx);
            a channels-last view (of ``out`` when given).
        """
        if torch.compiler.is_exporting():
            return corr_graph.lookup(self.levels, coords, self.taps)
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 2).float()
        pos = [(centre + 0.5) / 2**i - 0.5 for i in range(len(self.levels))]  # level i's pixel-centre frame
        return _write_windows(self.levels, pos, self.taps, self.shape, out)


def taps(radius: int, device) -> torch.Tensor:
    """Integer taps ``-r .. r+1``: a bilinear window of 2r+1 samples needs 2r+2 integer neighbours."""
    return torch.arange(-radius, radius + 2, device=device)


def pool2(corr: torch.Tensor) -> torch.Tensor:
    """``(n, 1, h, w)`` -> ``(n, 1, h/2, w/2)``: 2x2 average (``avg_pool2d``'s maths, odd edges dropped).

    Four strided sums: ~2x faster than ``avg_pool2d`` on these many tiny single-channel maps.
    """
    h2, w2 = corr.shape[-2] // 2, corr.shape[-1] // 2
    c = corr[..., : 2 * h2, : 2 * w2]
    rows = c[..., 0::2, :] + c[..., 1::2, :]  # pairs of rows first: the second sum is half the size
    return (rows[..., 0::2] + rows[..., 1::2]) * 0.25


class _Accumulator:
    """The one gradient buffer of a level. Holds no tensor of the graph, so that neither autograd
    node below refers back to the :class:`Level` (a cycle through the graph would leak the volume)."""

    __slots__ = ("grad", "like")

    def __init__(self, like: torch.Tensor):
        self.grad, self.like = None, (like.shape, like.dtype, like.device)


class _Source(torch.autograd.Function):
    """Links a volume to its lookups: backward hands on the gradient they accumulated."""

    @staticmethod
    def forward(ctx, vol, acc):
        ctx.acc = acc
        return vol.new_zeros(())

    @staticmethod
    def backward(ctx, _):
        grad, ctx.acc.grad = ctx.acc.grad, None
        return grad, None


class _Gather(torch.autograd.Function):
    """``gather(vol, 1, idx)`` whose backward scatter-adds into the level's one shared gradient."""

    @staticmethod
    def forward(ctx, token, vol, idx, acc):
        ctx.acc = acc
        ctx.save_for_backward(idx)
        return torch.gather(vol, 1, idx)

    @staticmethod
    def backward(ctx, grad_out):
        (idx,) = ctx.saved_tensors
        acc = ctx.acc
        if acc.grad is None:
            shape, dtype, device = acc.like
            acc.grad = torch.zeros(shape, dtype=dtype, device=device)
        acc.grad.scatter_add_(1, idx, grad_out.to(acc.grad.dtype))
        return grad_out.new_zeros(()), None, None, None


def ringed(corr: torch.Tensor) -> torch.Tensor:
    """``(n, 1, h, w)`` -> ``(n, 1, h+2, w+2)`` fp32 with a one-pixel zero ring (what :class:`Level` takes).

    Padded in the input's dtype, then converted: for bf16 about twice as fast as the other order.
    """
    return F.pad(corr, (1, 1, 1, 1)).float()


class Level:
    """One level of a correlation volume: ``n`` maps of ``h x w`` with a one-pixel zero ring.

    A window tap outside the map is clamped onto the ring and so reads zero, without masks.
    In training every iteration's lookup reads the level; autograd's own gather backward would fill
    a zero gradient of the whole volume per lookup and then add them up (most of a 2-scale training
    step). Here the lookups scatter into one shared buffer that is handed back once.

    Args:
        ring: ``(n, 1, h+2, w+2)`` fp32 maps whose outermost pixels are zero (see :func:`ringed`);
            fp32 even under bf16 autocast, because the lookup blends neighbours with fp32 weights.
    """

    def __init__(self, ring: torch.Tensor):
        n, _, h2, w2 = ring.shape
        self.h, self.w = h2 - 2, w2 - 2
        self.data = ring[..., 1:-1, 1:-1]  # the maps without the ring, differentiable (the reference lookup reads this)
        ring = ring.view(n, -1)
        self.vol, self.token, self.acc = ring, None, None
        if torch.is_grad_enabled() and ring.requires_grad:
            self.vol = ring.detach()
            self.acc = _Accumulator(self.vol)
            self.token = _Source.apply(ring, self.acc)

    def gather(self, idx: torch.Tensor) -> torch.Tensor:
        if self.token is None:
            return torch.gather(self.vol, 1, idx)
        return _Gather.apply(self.token, self.vol, idx, self.acc)


def _write_windows(levels, positions, taps, shape, out):
    """Every level's windows side by side in ``out`` ``(B, H, W, C)`` (concatenated, fp32, when None)."""
    B, H, W = shape
    n, c = B * H * W, (taps.numel() - 1) ** 2
    if out is None:
        wins = torch.cat([sample_windows(level, pos, taps) for level, pos in zip(levels, positions)], dim=1)
        return wins.view(B, H, W, len(levels) * c).permute(0, 3, 1, 2)
    flat = out.view(n, out.shape[-1])
    for i, (level, pos) in enumerate(zip(levels, positions)):
        flat[:, i * c : (i + 1) * c] = sample_windows(level, pos, taps)
    # A (B, H, W, C) tensor seen as (B, C, H, W): channels-last, what the GMA's convolutions want.
    return out[..., : len(levels) * c].permute(0, 3, 1, 2)


def sample_windows(level: Level, pos: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Bilinear ``(2r+1)^2`` windows around ``pos`` in each of a level's maps, zero outside the map.

    The window's offsets are whole pixels, so all its samples share one pair of bilinear weights:
    gather the ``(2r+2)^2`` integer neighbours once, then blend them along x and y. Positions and
    weights stay fp32.

    Args:
        level: ``n`` maps.
        pos: ``(n, 2)`` window centres (x, y), one per map, in the map's pixel-centre frame.
        taps: ``(2r+2,)`` integer offsets ``-r .. r+1`` (see :func:`taps`).
    Returns:
        ``(n, (2r+1)^2)`` samples, row-major (dy, dx).
    """
    n, k = pos.shape[0], taps.numel()
    base = torch.floor(pos)
    frac = pos - base
    base = base.long() + 1  # the ring shifts the map by one pixel
    xs = (base[:, 0:1] + taps).clamp(0, level.w + 1)  # (n, k), off-map taps land on the zero ring
    ys = (base[:, 1:2] + taps).clamp(0, level.h + 1)
    idx = (ys * (level.w + 2))[:, :, None] + xs[:, None, :]
    g = level.gather(idx.view(n, k * k)).view(n, k, k)
    fx, fy = frac[:, 0, None, None], frac[:, 1, None, None]
    gx = torch.lerp(g[:, :, :-1], g[:, :, 1:], fx)  # (n, k, k-1)
    win = torch.lerp(gx[:, :-1], gx[:, 1:], fy)  # (n, k-1, k-1)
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
        if torch.compiler.is_exporting():
            self.levels = corr_graph.band_levels(feat_s, feat_t, margin, tile)
        else:
            self.levels = [Level(ring) for ring in band_levels(feat_s, feat_t, margin, tile)]
        # Each source pixel's region origin (x, y) in the finest level's target frame.
        ys, xs = torch.meshgrid(torch.arange(H, device=feat_s.device), torch.arange(W, device=feat_s.device),
                                indexing="ij")
        origin = torch.stack([xs // tile * tile - margin, ys // tile * tile - margin], dim=-1).float()
        self.region_origin = origin.view(1, H * W, 2)
        self.origin = self.region_origin.expand(B, -1, -1).reshape(B * H * W, 2)
        self.taps = taps(radius, feat_s.device)

    def lookup(self, coords: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """As :meth:`CorrVolume.lookup`: ``(B, 2, H, W)`` positions -> ``(B, 2 (2r+1)^2, H, W)``."""
        if torch.compiler.is_exporting():
            return corr_graph.lookup(self.levels, coords, self.taps, self.region_origin)
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 2).float()
        # Level i of a region starts at origin / 2^i (whole cells: margin and tile are even).
        pos = [(centre + 0.5) / 2**i - 0.5 - self.origin / 2**i for i in range(len(self.levels))]
        return _write_windows(self.levels, pos, self.taps, self.shape, out)


def band_levels(feat_s: torch.Tensor, feat_t: torch.Tensor, margin: int, tile: int):
    """Both levels of the band volume, ringed (:func:`ringed`), fp32: ``(B*H*W, 1, L+2, L+2)`` and
    ``(B*H*W, 1, L/2+2, L/2+2)``, ``L = tile + 2 margin``.

    Level 0 holds each source pixel's ReLU correlation with its tile's target region, ringed, and
    level 1 the same pooled (:func:`pool2`) and ringed; values and gradients equal a direct build of
    the regions (tests/oracles.py). For a tile offset ``(oa, ob)`` the target tile of source tile
    ``(gy, gx)`` is ``(gy+oa, gx+ob)``: in the row-major grid of target tiles, a fixed distance from
    the source tile's index once both grids have the same row length. So each offset is one batched
    GEMM over slices of the two tile arrays, with no copy of the regions; the price is that the
    batch runs over every column of the padded target grid (``nx + 2m`` instead of ``nx``; the
    extra products are dropped). See :class:`_BandVolume`.
    """
    B, D, H, W = feat_s.shape
    T, m = tile, margin // tile
    Hp, Wp = -(-H // T) * T, -(-W // T) * T
    ny, nx = Hp // T, Wp // T
    gw = nx + 2 * m  # tile columns of the padded target grid
    dev = feat_s.device
    dtype = torch.get_autocast_dtype(dev.type) if torch.is_autocast_enabled(dev.type) else feat_s.dtype
    # (B, tiles, T*T, D), row-major tiles: the source padded to gw tile columns (zeros), the target
    # padded by the margin (zeros beyond the image).
    fs = F.pad(feat_s.to(dtype) * D**-0.5, (0, Wp - W + 2 * margin, 0, Hp - H))
    fs = fs.view(B, D, ny, T, gw, T).permute(0, 2, 4, 3, 5, 1).reshape(B, ny * gw, T * T, D)
    ft = F.pad(feat_t.to(dtype), (margin, Wp - W + margin, margin, Hp - H + margin))
    ft = ft.view(B, D, ny + 2 * m, T, gw, T).permute(0, 2, 4, 3, 5, 1).reshape(B, (ny + 2 * m) * gw, T * T, D)
    return _BandVolume.apply(fs.contiguous(), ft.contiguous(), (B, H, W, T, m, ny, nx))


class _BandVolume(torch.autograd.Function):
    """Tile arrays -> both ringed levels of the band volume (:func:`band_levels`), with its own backward.

    Autograd through the plain ops (reorder, ReLU, ring, 2x2 pooling) filled and copied a dozen
    full-size (~230 MB at batch 8) gradient buffers per training step; here the backward is one
    pass that adds the pooled level's gradient to level 0's, masks it by the ReLU and reorders it,
    then 50 GEMMs on slices (the reference build's backward took a transposition copy and a slow
    strided GEMM of the whole regions: ~1.6 s of a 4.6 s ihn-2s step). Gradients are summed in fp32
    and returned in the inputs' dtype.
    """

    @staticmethod
    def forward(ctx, fs, ft, geometry):
        B, H, W, T, m, ny, nx = geometry  # ny x nx source tiles of T x T, margin m tiles
        J, TT, k, L, gw = _dims(geometry)
        Hp, Wp = ny * T, nx * T
        prod = fs.new_empty(B, k, k, J, TT, TT)  # (b, oa, ob, j, (sy, sx), (ty, tx))
        for b, oa, ob, o, n in _offsets(B, k, gw, J, ft.shape[1]):
            torch.bmm(fs[b, :n], ft[b, o : o + n].transpose(1, 2), out=prod[b, oa, ob, :n])
        # Zero-filled whole: writing only the ring's sides is slower (strided writes touch the same cache lines).
        ring = torch.zeros(B, Hp, Wp, L + 2, L + 2, device=fs.device)
        # (b, oa, ob, gy, gx, sy, sx, ty, tx) -> (b, gy, sy, gx, sx, oa, ty, ob, tx), columns gx < nx:
        # one copy reorders and converts to fp32, straight into the ring's interior.
        _interior(ring, ny, nx, T, k).copy_(_products_view(prod, ny, nx, gw, T, k))
        ring.relu_()  # on the contiguous fp32 result: bf16 element-wise ops are several times slower here
        if (Hp, Wp) != (H, W):
            ring = ring[:, :H, :W].contiguous()
        ring0 = ring.view(B * H * W, 1, L + 2, L + 2)
        ring1 = ringed(pool2(ring0[..., 1:-1, 1:-1]))
        ctx.save_for_backward(fs, ft, ring0)
        ctx.geometry = geometry
        return ring0, ring1

    @staticmethod
    def backward(ctx, g0, g1):
        fs, ft, ring0 = ctx.saved_tensors
        B, H, W, T, m, ny, nx = ctx.geometry
        J, TT, k, L, gw = _dims(ctx.geometry)
        n = B * H * W
        # The regions' gradient: level 0's interior, plus a quarter of level 1's for each of the 2x2
        # pixels it averaged, where the ReLU passed.
        if g0 is None:
            g0 = torch.zeros_like(ring0)
        g0 = g0[:, 0, 1:-1, 1:-1].view(n, L // 2, 2, L // 2, 2)
        if g1 is None:
            g = g0.contiguous()
        else:  # one pass: level 0's gradient plus the pooled level's, broadcast over each 2x2 cell
            g = torch.add(g0, g1[:, 0, 1:-1, 1:-1].reshape(n, L // 2, 1, L // 2, 1), alpha=0.25)
        g = g.view(n, L, L).masked_fill_(ring0[:, 0, 1:-1, 1:-1] <= 0, 0)  # the ReLU's gradient
        if (ny * T, nx * T) != (H, W):
            full = torch.zeros(B, ny * T, nx * T, L, L, device=g.device)
            full[:, :H, :W] = g.view(B, H, W, L, L)
            g = full
        gprod = fs.new_zeros(B, k, k, J, TT, TT)  # tile columns past the grid get no gradient
        _products_view(gprod, ny, nx, gw, T, k).copy_(g.view(B, ny, T, nx, T, k, T, k, T))
        gfs = torch.zeros(fs.shape, device=fs.device) if ctx.needs_input_grad[0] else None
        gft = torch.zeros(ft.shape, device=ft.device) if ctx.needs_input_grad[1] else None
        for b, oa, ob, o, cnt in _offsets(B, k, gw, J, ft.shape[1]):
            gp = gprod[b, oa, ob, :cnt]  # (cnt, source px, target px)
            if gfs is not None:
                gfs[b, :cnt] += torch.bmm(gp, ft[b, o : o + cnt])
            if gft is not None:
                gft[b, o : o + cnt] += torch.bmm(gp.transpose(1, 2), fs[b, :cnt])
        return (None if gfs is None else gfs.to(fs.dtype)), (None if gft is None else gft.to(ft.dtype)), None


def _dims(geometry):
    """``(J, T*T, k, L, gw)`` of a band geometry: source tiles in the padded grid, pixels per tile,
    region tiles per side, region size, tile columns of the padded grids."""
    _, _, _, T, m, ny, nx = geometry
    gw = nx + 2 * m
    return ny * gw, T * T, 2 * m + 1, T + 2 * m * T, gw


def _products_view(prod, ny, nx, gw, T, k):
    """``(B, k, k, J, T*T, T*T)`` products seen as ``(b, gy, sy, gx, sx, oa, ty, ob, tx)``, columns ``gx < nx``."""
    B = prod.shape[0]
    return prod.view(B, k, k, ny, gw, T, T, T, T)[:, :, :, :, :nx].permute(0, 3, 5, 4, 6, 1, 7, 2, 8)


def _interior(ring, ny, nx, T, k):
    """``(B, Hp, Wp, L+2, L+2)`` regions' interiors seen as ``(b, gy, sy, gx, sx, oa, ty, ob, tx)``."""
    B, S = ring.shape[0], ring.shape[-1]
    return ring.view(B, ny, T, nx, T, S, S)[..., 1:-1, 1:-1].view(B, ny, T, nx, T, k, T, k, T)


def _offsets(B: int, k: int, gw: int, J: int, n_t: int):
    """``(b, oa, ob, o, n)``: the target tile distance ``o`` of each offset and how many source tiles
    ``n`` have their target tile inside the grid (the rest are tile columns past it, never used)."""
    for b in range(B):
        for oa in range(k):
            for ob in range(k):
                o = oa * gw + ob
                yield b, oa, ob, o, min(J, n_t - o)
