"""The correlation volumes and their lookup in the form an exported graph takes (``torch.onnx``).

The same values as :class:`~ihn_cli.model.corr.CorrVolume` and
:class:`~ihn_cli.model.corr.BandCorrVolume` (tests/test_export.py runs both), laid out for a graph
runtime rather than for PyTorch's eager kernels:

* the lookup works channels first, on ``(B, ..., N)`` tensors with one source position per element
  of the last axis: a window's taps on the leading axes, so that its shifted windows are whole
  blocks, the blend weights broadcast along runs of ``N``, and the result is the GMA's
  ``(B, C, H, W)`` input as it is (no transposition);
* the volumes keep the layout their matrix product gives (a band region stays cut into its
  target tiles), and the lookup's index arithmetic follows it, so no volume is reordered or
  copied into a ring: taps off a map get zero blend weight instead of reading a zero ring;
* the 2x2 pooling of the all-pairs volume is one ``avg_pool2d`` of ``(n, 1, h, w)`` maps, of a
  band volume's ``T x T`` target tiles one product with a constant matrix;
* the bilinear blend is ``a w0 + b w1`` (``lerp`` exports as two blends and a ``Where``).

Map axes: a map's row (column) ``v`` lies at ``(v // cell) outer + (v % cell) inner`` elements
from the map's first element, ``cell`` the tile side for band regions, the whole side otherwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


class FlatLevel:
    """One level of a volume in a graph: each batch item's ``N`` maps of ``h x w`` in one ``(B, M)``
    tensor, map ``i``'s pixel ``(y, x)`` at ``start[i] + rows(y) + cols(x)``.

    Args:
        flat: ``(B, M)`` the maps.
        start: ``(N,)`` int64, each map's first element.
        rows, cols: ``(size, cell, outer, inner)`` of the map's y and x axes (see the module doc).
    """

    def __init__(self, flat: torch.Tensor, start: torch.Tensor, rows: tuple, cols: tuple):
        self.flat, self.start, self.rows, self.cols = flat, start, rows, cols


def all_pairs_levels(feat_s: torch.Tensor, feat_t: torch.Tensor) -> list[FlatLevel]:
    """Both levels of :class:`~ihn_cli.model.corr.CorrVolume`: ``(B, H*W, H*W)`` ReLU products
    (source major, each map row-major) and their 2x2 pool ``(B, H*W, H/2 * W/2)``."""
    B, D, H, W = feat_s.shape
    N, dev = H * W, feat_s.device
    fs = feat_s.flatten(2).transpose(1, 2) * D**-0.5  # (B, HW, D)
    vol = torch.relu(torch.bmm(fs, feat_t.flatten(2)))  # (B, HW, HW)
    pooled = F.avg_pool2d(vol.reshape(B * N, 1, H, W), 2)  # odd edges dropped, as pool2
    h, w = H // 2, W // 2
    return [FlatLevel(vol.reshape(B, -1), torch.arange(N, device=dev) * N, (H, H, 0, W), (W, W, 0, 1)),
            FlatLevel(pooled.reshape(B, -1), torch.arange(N, device=dev) * (h * w), (h, h, 0, w), (w, w, 0, 1))]


def band_levels(feat_s: torch.Tensor, feat_t: torch.Tensor, margin: int, tile: int) -> list[FlatLevel]:
    """Both levels of :class:`~ihn_cli.model.corr.BandCorrVolume` (:func:`~ihn_cli.model.corr.band_levels`'
    values), batch-size agnostic (the eager per-pair loop of GEMMs would fix the batch size in the
    graph): one Gather of each source tile's ``(2m+1)^2`` target tiles and one broadcast MatMul.

    Level 0 is the product as it comes, ``(B, tiles, oa, ob, s, ty, tx)``: for source tile ``j``,
    target tile offset ``(oa, ob)`` and source pixel ``s`` of the tile, the ``T x T`` target tile.
    Region pixel ``(y, x)`` is target tile ``(y // T, x // T)``'s pixel ``(y % T, x % T)``. Level 1
    pools each target tile to ``T/2 x T/2`` (the pooled cells never straddle tiles: ``T`` is even),
    as a product with :func:`_tile_pool`.
    """
    B, D, H, W = feat_s.shape
    T, m = tile, margin // tile
    k, L, TT = 2 * m + 1, tile + 2 * margin, tile * tile
    Hp, Wp = -(-H // T) * T, -(-W // T) * T  # padded to whole tiles
    ny, nx = Hp // T, Wp // T
    dev = feat_s.device
    fs = F.pad(feat_s * D**-0.5, (0, Wp - W, 0, Hp - H))
    fs = fs.view(B, D, ny, T, nx, T).permute(0, 2, 4, 3, 5, 1).reshape(B, ny * nx, 1, TT, D)
    ft = F.pad(feat_t, (margin, Wp - W + margin, margin, Hp - H + margin))  # zeros beyond the image
    ft = ft.view(B, D, ny + 2 * m, T, nx + 2 * m, T).permute(0, 2, 4, 1, 3, 5).reshape(B, -1, D, TT)
    gy, gx = torch.meshgrid(torch.arange(ny, device=dev), torch.arange(nx, device=dev), indexing="ij")
    oa, ob = torch.meshgrid(torch.arange(k, device=dev), torch.arange(k, device=dev), indexing="ij")
    pick = (gy.reshape(-1, 1) + oa.reshape(1, -1)) * (nx + 2 * m) + gx.reshape(-1, 1) + ob.reshape(1, -1)
    nb = ft.index_select(1, pick.reshape(-1)).view(B, ny * nx, k * k, D, TT)
    vol = torch.relu(torch.matmul(fs, nb))  # (B, tiles, k*k, source px, target px)
    t = T // 2
    pooled = vol.reshape(-1, TT) @ _tile_pool(T, dev)  # (B * tiles * k*k * TT, t*t)
    # Source pixel (y, x): tile (y // T) nx + x // T, pixel (y % T) T + x % T of it.
    ys, xs = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    tile_of, pixel = (ys // T * nx + xs // T).reshape(-1), (ys % T * T + xs % T).reshape(-1)
    levels = []
    for flat, c in ((vol, T), (pooled, t)):  # cell side c: a target tile's side at that level
        cell = c * c
        levels.append(FlatLevel(flat.reshape(B, -1), tile_of * (k * k * TT * cell) + pixel * cell,
                                (L * c // T, c, k * TT * cell, c), (L * c // T, c, TT * cell, 1)))
    return levels


def _tile_pool(T: int, device) -> torch.Tensor:
    """``(T*T, T*T/4)``: the 2x2 average of a row-major ``T x T`` tile as a matrix (0.25 where target
    pixel ``(y, x)`` falls in cell ``(y // 2, x // 2)``). A product with it is a plain GEMM of the
    volume's rows, which both runtimes run faster than pooling many tiny maps."""
    y, x = torch.arange(T, device=device).repeat_interleave(T), torch.arange(T, device=device).repeat(T)
    cell = (y // 2 * (T // 2) + x // 2)[:, None] == torch.arange(T * T // 4, device=device)
    return cell.float() * 0.25


def lookup(levels: list[FlatLevel], coords: torch.Tensor, taps: torch.Tensor,
           origin: torch.Tensor | None = None) -> torch.Tensor:
    """The windows of :meth:`~ihn_cli.model.corr.CorrVolume.lookup` from graph levels.

    Args:
        levels: finest first, ``H*W`` maps each (row-major source positions), level ``i`` at
            ``2^-i`` of the finest one's resolution.
        coords: ``(B, 2, H, W)`` positions (x, y) in feature pixels of the finest level.
        taps: ``(2r+2,)`` integer offsets (:func:`~ihn_cli.model.corr.taps`).
        origin: optional ``(1, H*W, 2)`` origin of each position's map in the finest level's
            frame (a band volume's regions).
    Returns:
        ``(B, 2 (2r+1)^2, H, W)`` fp32, finest level first, window row-major (dy, dx).
    """
    B, _, H, W = coords.shape
    pos = coords.float().reshape(B, 2, 1, H * W)
    if origin is not None:
        origin = origin.transpose(1, 2).reshape(1, 2, 1, H * W)
    wins = []
    for i, level in enumerate(levels):
        p = (pos + 0.5) / 2**i - 0.5  # level i's pixel-centre frame
        if origin is not None:
            p = p - origin / 2**i
        wins.append(_windows(level, p, taps))
    return torch.cat(wins, dim=1).view(B, -1, H, W)


def _axis(v: torch.Tensor, axis: tuple):
    """Integer-valued float positions ``v`` on a map axis -> (int64 element offsets, 1 on the map
    else 0); positions off the map are clamped onto it (their weight is zero)."""
    size, cell, outer, inner = axis
    on = ((v >= 0) & (v <= size - 1)).float()
    v = v.clamp(0, size - 1)
    if cell < size:
        c = torch.floor(v / cell)  # exact: small integers
        v = c * outer + (v - c * cell) * inner
    else:
        v = v * inner
    return v.long(), on


def _windows(level: FlatLevel, pos: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """``(B, 2, 1, N)`` window centres (x, y) in the level's maps -> ``(B, (2r+1)^2, N)`` bilinear
    samples, zero off the map (:func:`~ihn_cli.model.corr.sample_windows`' values)."""
    B, N, k = pos.shape[0], pos.shape[-1], taps.numel()
    base = torch.floor(pos)
    frac = pos - base
    t = base + taps.view(1, 1, k, 1).float()  # (B, 2, k, N) the integer neighbours
    cols, on_x = _axis(t[:, 0], level.cols)  # (B, k, N)
    rows, on_y = _axis(t[:, 1], level.rows)
    idx = (rows + level.start)[:, :, None] + cols[:, None]  # (B, k, k, N)
    g = torch.gather(level.flat, 1, idx.reshape(B, k * k * N)).view(B, k, k, N)
    fx, fy = frac[:, 0], frac[:, 1]  # (B, 1, N)
    # Blend weights of the left/right (upper/lower) neighbour, zero for a neighbour off the map.
    wx0, wx1 = ((1 - fx) * on_x[:, :-1])[:, None], (fx * on_x[:, 1:])[:, None]  # (B, 1, k-1, N)
    wy0, wy1 = ((1 - fy) * on_y[:, :-1])[:, :, None], (fy * on_y[:, 1:])[:, :, None]  # (B, k-1, 1, N)
    gx = g[:, :, :-1] * wx0 + g[:, :, 1:] * wx1  # (B, k, k-1, N)
    win = gx[:, :-1] * wy0 + gx[:, 1:] * wy1  # (B, k-1, k-1, N)
    return win.reshape(B, (k - 1) ** 2, N)
