"""The cells the full-resolution refinement matches: texture, choice, crops, sampling.

A level's target is cut into a grid of ``patch x patch`` cells from its top-left corner; a cell is
named by its top-left pixel ``(x, y)`` (int), or by its centre ``(x, y) + (patch - 1) / 2``. The
cells with the most two-dimensional texture, spread over the image, are the ones matched.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel to a target pixel;
pixel centres at integer coordinates; sizes ``(w, h)``; images ``(h, w)`` float32 gray.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import geometry as geo

__all__ = ["PATCH", "MAX_PATCHES", "COARSE_PATCH", "SPREAD", "PREFILTER_SIGMA", "texture", "choose_cells",
           "cell_grid", "crop_cells", "sample", "prefilter", "percentile", "median", "wh", "scaled"]

#: Side of the matched cells, px at the working size.
PATCH = 16
#: At most this many cells per level (the most textured).
MAX_PATCHES = 200
#: Side of the cells at the levels coarser than the working size.
COARSE_PATCH = 16
#: Cells are chosen evenly from SPREAD x SPREAD regions of the image.
SPREAD = 4
#: Light pre-filter against noise and JPEG blocks (Gaussian sigma, px of each level).
PREFILTER_SIGMA = 0.8


def wh(a: np.ndarray) -> tuple[int, int]:
    """The ``(w, h)`` of an image array."""
    return int(a.shape[1]), int(a.shape[0])


def scaled(g: np.ndarray, f: float) -> tuple[int, int]:
    """The ``(w, h)`` of ``g`` resized by the factor ``f`` (at least 1 x 1)."""
    h, w = g.shape[:2]
    return max(1, round(w * f)), max(1, round(h * f))


def prefilter(g: np.ndarray) -> np.ndarray:
    """``g`` blurred by :data:`PREFILTER_SIGMA` (Gaussian), as every level is before matching."""
    return cv2.GaussianBlur(g, (0, 0), PREFILTER_SIGMA) if PREFILTER_SIGMA > 0 else g


# percentile and median: numpy's, the same values, for finite arrays. np.percentile, np.median and
# np.unique import numpy.ma on their first call, a cost at the start of every process.


def percentile(a: np.ndarray, q: float) -> float:
    """``np.percentile(a, q)`` (its default, linear interpolation between the two nearest ranks)."""
    a = np.asarray(a, np.float64).ravel()
    n = a.size
    at = (n - 1) * (q / 100)  # the rank, a fraction, as numpy computes it
    if at >= n - 1:
        return float(a.max())
    lo = int(np.floor(at))
    part = np.partition(a, (lo, lo + 1))
    below, above = part[lo], part[lo + 1]
    # numpy's interpolation, from the nearer end.
    t, d = at - lo, above - below
    return float(above - d * (1 - t) if t >= 0.5 else below + d * t)


def median(a: np.ndarray) -> float:
    """``np.median(a)``: the middle value, or the mean of the two middle values."""
    a = np.asarray(a, np.float64).ravel()
    half = a.size // 2
    if a.size % 2:
        return float(np.partition(a, half)[half])
    part = np.partition(a, (half - 1, half))
    return float((part[half - 1] + part[half]) / 2)


def texture(tgt: np.ndarray, patch: int) -> np.ndarray:
    """``(ny, nx)`` the smaller eigenvalue of the structure tensor summed over each ``patch``-cell of a
    grid from ``tgt``'s top-left corner (how well the cell pins a 2-D shift); flat cells are 0."""
    h, w = tgt.shape
    ny, nx = h // patch, w // patch
    gx = cv2.Sobel(tgt, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(tgt, cv2.CV_32F, 0, 1, ksize=3)

    def cell_sum(a):  # the cells' rows summed first: contiguous runs, twice as fast as both axes at once
        rows = a[: ny * patch, : nx * patch].reshape(ny, patch, nx * patch).sum(axis=1, dtype=np.float64)
        return rows.reshape(ny, nx, patch).sum(axis=2)

    sxx, syy, sxy = cell_sum(gx * gx), cell_sum(gy * gy), cell_sum(gx * gy)
    lam_min = 0.5 * (sxx + syy) - np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy ** 2, 0.0))
    if lam_min.size:
        # Texture floor: a cell flatter than a small share of the image's best ones says nothing.
        lam_min[lam_min <= 0.02 * percentile(lam_min, 90) + 1e-9] = 0.0
    return lam_min


def choose_cells(tex: np.ndarray, patch: int, radius: int, tgt_wh, src_wh, src_H_tgt, max_patches: int) -> np.ndarray:
    """Top-left corners ``(K, 2)`` int (x, y) of the cells to match: textured (``tex``, from
    :func:`texture`), their search window (``radius`` px around) inside the target, their four
    corners inside the source once mapped by ``src_H_tgt`` (not checked when it is None); at most
    ``max_patches``, spread over the image."""
    ny, nx = tex.shape
    iy, ix = np.nonzero(tex > 0)
    x0, y0 = ix * patch, iy * patch
    w, h = tgt_wh
    ok = (x0 >= radius) & (y0 >= radius) & (x0 + patch + radius <= w) & (y0 + patch + radius <= h)
    if ok.any() and src_H_tgt is not None:
        corners = np.array([(dx, dy) for dx in (0, patch - 1) for dy in (0, patch - 1)], np.float64)
        quad = np.stack([x0, y0], axis=1)[:, None, :] + corners  # (K, 4, 2)
        with np.errstate(all="ignore"):
            sq = geo.project_many(np.asarray(src_H_tgt, np.float64), quad.reshape(-1, 2)).reshape(-1, 4, 2)
        inside = np.all((sq[..., 0] >= 0) & (sq[..., 0] <= src_wh[0] - 1) & (sq[..., 1] >= 0)
                        & (sq[..., 1] <= src_wh[1] - 1), axis=1)
        ok &= inside
    iy, ix = iy[ok], ix[ok]
    lam = tex[iy, ix]
    # Spread over the image: the cells are ranked within each of SPREAD x SPREAD regions, and the
    # best of every region come first (a fit from one textured corner extrapolates badly).
    region = (iy * SPREAD // max(ny, 1)) * SPREAD + ix * SPREAD // max(nx, 1)
    by_texture = np.argsort(-lam, kind="stable")
    rank = np.empty(len(iy), int)
    for r in np.flatnonzero(np.bincount(region)):  # the regions present, ascending (np.unique: see percentile)
        members = by_texture[region[by_texture] == r]
        rank[members] = np.arange(len(members))
    order = np.lexsort((-lam, rank))[:max_patches]
    return np.stack([ix[order] * patch, iy[order] * patch], axis=1).astype(int)


def cell_grid(cells: np.ndarray, patch: int) -> np.ndarray:
    """The pixels of each cell: ``(K * patch * patch, 2)`` float64 (x, y), cell by cell, row by row."""
    yy, xx = np.divmod(np.arange(patch * patch), patch)
    grid = np.empty((len(cells), patch * patch, 2), np.float64)
    grid[..., 0] = cells[:, 0, None] + xx
    grid[..., 1] = cells[:, 1, None] + yy
    return grid.reshape(-1, 2)


def crop_cells(img: np.ndarray, cells: np.ndarray, patch: int) -> np.ndarray:
    """``img``'s ``patch``-cells with top-left corners ``cells`` ``(K, 2)`` (x, y), each inside
    ``img``: ``(K, patch, patch)``, a copy."""
    windows = np.lib.stride_tricks.sliding_window_view(img, (patch, patch))
    return windows[cells[:, 1], cells[:, 0]]


def sample(src: np.ndarray, src_H_tgt, cells: np.ndarray, patch: int) -> np.ndarray:
    """The source seen through ``src_H_tgt`` at each target cell: ``(K, patch, patch)`` float32
    (bilinear; NaN outside the source). One ``cv2.remap`` for all the cells."""
    if len(cells) == 0:
        return np.zeros((0, patch, patch), np.float32)
    sp = geo.project_many(np.asarray(src_H_tgt, np.float64), cell_grid(cells, patch)).astype(np.float32)
    out = cv2.remap(src, sp[:, 0].reshape(-1, patch), sp[:, 1].reshape(-1, patch), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    return out.reshape(len(cells), patch, patch)
