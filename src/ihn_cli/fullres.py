"""Full-resolution refinement: patch shifts by subpixel NCC, one robust fit of the homography.

The network sees both images at 128 x 128, so its answer is only as precise as that frame. This
stage takes an estimate (the network's) to the precision of the images' own pixels, coarse to
fine over a pyramid (1/4 -> 1/2 -> 1 of the working size, fewer levels for small images):

1. the source is warped into the target's frame with the current estimate;
2. a grid of ``PATCH x PATCH`` cells is laid over the target; the cells with the most
   two-dimensional texture (the smaller eigenvalue of the structure tensor) are kept;
3. each kept cell of the warped source is searched for in the target within ``+-radius`` px
   (``cv2.matchTemplate``, ``TM_CCOEFF_NORMED``: insensitive to gain and offset, hence to lighting
   and, locally, to gamma); the peak, refined to subpixel by a parabola through its neighbours,
   is the cell's residual shift. A peak that is weak or on the window's edge drops the cell;
4. the shifts become correspondences ``warped-frame centre -> centre + shift``, and ONE robust fit
   (MAGSAC++, ``cv2.USAC_MAGSAC``) gives the residual homography ``D``; cells on things that moved
   (people, cars) disagree with the rest and fall out as outliers; ``D`` is composed onto the
   estimate. The finest level runs again, with a smaller radius, until its update moves no corner
   by more than :data:`CONVERGED_PX`;
5. :func:`polish`: Gauss-Newton on the homography's 8 parameters over all the pixels of the inlier
   cells, each cell normalised to zero mean and unit norm (its own gain and offset): the last
   fraction of a pixel, which the cells' separate shifts leave.

:func:`ihn_cli.fullres_restart.refine_or_restart` (what ``--refine fullres`` runs) keeps that
answer when most of its cells are inliers; otherwise it runs the stage again from several starts
and keeps the best by one photometric score (:func:`agreement`) common to all of them.

A guard keeps the starting estimate when the stage finds too few cells or inliers, gives a
degenerate warp, moves a corner too far, or lowers the photometric agreement (NCC on the overlap
at the working size); the result says which (``status``, ``detail``). The finest level's
statistics (cells matched, inliers, their share, the inliers' residual) are in the result, as
evidence of how well the answer is supported.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as geo
from .photometric import gray_float
from .refine import RefineResult

__all__ = [
    "MAX_SIDE",
    "PATCH",
    "MAX_PATCHES",
    "MIN_PATCH_NCC",
    "MIN_INLIERS",
    "MIN_INLIER_FRACTION",
    "START_ERROR_MODEL_PX",
    "FullresResult",
    "level_factors",
    "match_patches",
    "refine_fullres",
    "agreement",
    "cell_agreement",
    "polish",
]

log = logging.getLogger("ihn_cli")

#: Largest long side, px, at which the stage works; bigger images are shrunk (area averaging).
MAX_SIDE = 4096
#: Side of the matched cells, px at each level.
PATCH = 16
#: At most this many cells per level (the most textured).
MAX_PATCHES = 200
#: Side of the cells at the levels coarser than the working size.
COARSE_PATCH = 16
#: Cells are chosen evenly from SPREAD x SPREAD regions of the image.
SPREAD = 4
#: A cell's NCC peak must reach this to count.
MIN_PATCH_NCC = 0.6
#: The coarsest level's long side stays at least this (and the pyramid has at most three levels).
MIN_LEVEL_SIDE = 200
#: The start's expected worst corner error, px of the network's 128 frame: the coarsest level's
#: search radius covers it.
START_ERROR_MODEL_PX = 4.0
#: Search radius, px, at the levels after the coarsest, and at the finest level's second run.
FINE_RADIUS = 3
LAST_RADIUS = 2
#: The finest level runs again (at most MAX_EXTRA_RUNS times) while its last update moved a corner
#: by more than CONVERGED_PX px of the working size.
CONVERGED_PX = 0.05
MAX_EXTRA_RUNS = 4
#: The last step (:func:`polish`): at most POLISH_ITERS Gauss-Newton steps, until one moves a
#: corner by less than POLISH_STEP_PX px of the working size.
POLISH_ITERS = 10
POLISH_STEP_PX = 0.005
#: MAGSAC++'s threshold, px of the level.
FIT_THRESHOLD_PX = 1.0
#: The guard: at least this many inliers, and this share of the cells matched, at the finest level.
MIN_INLIERS = 12
MIN_INLIER_FRACTION = 0.3
#: Divergence limit: a corner may move at most this far from the start, px of the 128 frame.
MAX_SHIFT_MODEL_PX = 8.0
#: Light pre-filter against noise and JPEG blocks (Gaussian sigma, px of each level).
PREFILTER_SIGMA = 0.8


@dataclass
class FullresResult(RefineResult):
    """What :func:`refine_fullres` did: a :class:`ihn_cli.refine.RefineResult` with the fit's evidence.

    Attributes:
        tgt_H_src: ``(3, 3)`` float64, the refined estimate, or the start when it was not kept.
        refined: whether the refined estimate was kept.
        status: ``"ok"`` (kept); ``"failed"`` (too few textured cells, matches or inliers, or a
            degenerate fit); ``"diverged"`` (a corner moved more than the limit); ``"worse"``
            (the photometric agreement went down).
        detail: one line that says why, for logs.
        ncc_before, ncc_after: NCC on the overlap at the working size, at the start and at the
            refined estimate (None where not computed).
        shift_px: the largest corner move from the start, target pixels (None where not computed).
        patches: cells matched at the last level run; inliers: those the fit kept;
        inlier_fraction: ``inliers / patches``; residual_px: the inliers' RMS distance to the
            fit, target pixels (None without a fit).
        levels: pyramid levels run; elapsed_ms: wall time.
        start: the start of the answer: ``"given"`` (the estimate passed in), or one of
            :func:`ihn_cli.fullres_restart.refine_or_restart`'s retries.
    """

    patches: int = 0
    inliers: int = 0
    inlier_fraction: float = 0.0
    residual_px: float | None = None
    start: str = "given"

    def stats(self) -> dict:
        """The finest level's evidence, JSON-able: patches, inliers, inlier_fraction, residual_px."""
        return {"patches": int(self.patches), "inliers": int(self.inliers),
                "inlier_fraction": float(self.inlier_fraction),
                "residual_px": None if self.residual_px is None else float(self.residual_px)}


def level_factors(long_side: int, min_level_side: int = MIN_LEVEL_SIDE, max_levels: int = 3) -> list[float]:
    """Pyramid scale factors, coarse to fine: halvings while the level's long side stays
    >= ``min_level_side``, at most ``max_levels`` levels; always ends with 1.0."""
    factors = [1.0]
    while len(factors) < max_levels and long_side * factors[0] / 2 >= min_level_side:
        factors.insert(0, factors[0] / 2)
    return factors


def _wh(a: np.ndarray) -> tuple[int, int]:
    return int(a.shape[1]), int(a.shape[0])


def _texture(tgt: np.ndarray, patch: int) -> np.ndarray:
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


# percentile and median: numpy's, the same values, for finite arrays. np.percentile, np.median and
# np.unique import numpy.ma on their first call, a cost at the start of every process.


def percentile(a: np.ndarray, q: float) -> float:
    """``np.percentile(a, q)`` (its default, linear interpolation between the two nearest ranks)."""
    a = np.asarray(a, np.float64).ravel()
    n = a.size
    qf = q / 100
    at = (n - 1) * qf  # the rank, a fraction, as numpy computes it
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


def _cells(texture: np.ndarray, patch: int, radius: int, tgt_wh, src_wh, src_H_tgt, max_patches: int) -> np.ndarray:
    """Top-left corners ``(K, 2)`` int (x, y) of the cells to match: textured, their search window
    (``radius`` px around) inside the target, their four corners inside the source once mapped by
    ``src_H_tgt`` (not checked when it is None); at most ``max_patches``, spread over the image."""
    ny, nx = texture.shape
    iy, ix = np.nonzero(texture > 0)
    x0, y0 = ix * patch, iy * patch
    w, h = tgt_wh
    ok = (x0 >= radius) & (y0 >= radius) & (x0 + patch + radius <= w) & (y0 + patch + radius <= h)
    if ok.any() and src_H_tgt is not None:
        corners = np.array([(dx, dy) for dx in (0, patch - 1) for dy in (0, patch - 1)], np.float64)
        quad = np.stack([x0, y0], axis=1)[:, None, :] + corners  # (K, 4, 2)
        with np.errstate(all="ignore"):
            sq = _project_many(np.asarray(src_H_tgt, np.float64), quad.reshape(-1, 2)).reshape(-1, 4, 2)
        inside = np.all((sq[..., 0] >= 0) & (sq[..., 0] <= src_wh[0] - 1) & (sq[..., 1] >= 0)
                        & (sq[..., 1] <= src_wh[1] - 1), axis=1)
        ok &= inside
    iy, ix = iy[ok], ix[ok]
    lam = texture[iy, ix]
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


def _project_many(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """:func:`ihn_cli.geometry.project` of ``(N, 2)`` float64 points by OpenCV, many times faster
    for the tens of thousands of pixels of a level's cells. OpenCV answers ``(0, 0)`` where a point
    maps to the horizon (``w`` near 0); those points are projected again by numpy (inf or huge)."""
    out = cv2.perspectiveTransform(pts[None], H)[0]
    horizon = (out[:, 0] == 0) & (out[:, 1] == 0)
    if horizon.any():
        with np.errstate(all="ignore"):
            out[horizon] = geo.project(H, pts[horizon])
    return out


def _cell_grid(cells: np.ndarray, patch: int) -> np.ndarray:
    """The pixels of each cell: ``(K * patch * patch, 2)`` float64 (x, y), cell by cell, row by row."""
    yy, xx = np.divmod(np.arange(patch * patch), patch)
    grid = np.empty((len(cells), patch * patch, 2), np.float64)
    grid[..., 0] = cells[:, 0, None] + xx
    grid[..., 1] = cells[:, 1, None] + yy
    return grid.reshape(-1, 2)


def _crop_cells(img: np.ndarray, cells: np.ndarray, patch: int) -> np.ndarray:
    """``img``'s ``patch``-cells with top-left corners ``cells`` ``(K, 2)`` (x, y), each inside
    ``img``: ``(K, patch, patch)``, a copy."""
    windows = np.lib.stride_tricks.sliding_window_view(img, (patch, patch))
    return windows[cells[:, 1], cells[:, 0]]


def _sample(src: np.ndarray, src_H_tgt, cells: np.ndarray, patch: int) -> np.ndarray:
    """The source seen through ``src_H_tgt`` at each target cell: ``(K, patch, patch)`` float32
    (bilinear; NaN outside the source). One ``cv2.remap`` for all the cells."""
    if len(cells) == 0:
        return np.zeros((0, patch, patch), np.float32)
    sp = _project_many(np.asarray(src_H_tgt, np.float64), _cell_grid(cells, patch)).astype(np.float32)
    out = cv2.remap(src, sp[:, 0].reshape(-1, patch), sp[:, 1].reshape(-1, patch), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    return out.reshape(len(cells), patch, patch)


def _vertex(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The vertices of the parabolas through ``(-1, a), (0, b), (1, c)`` (arrays), clipped to +-0.5."""
    den = a - 2.0 * b + c
    with np.errstate(all="ignore"):
        return np.where(den >= 0, 0.0, np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def match_patches(templates: np.ndarray, tgt: np.ndarray, cells: np.ndarray, radius: int,
                  min_ncc: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each template (the source seen at a target cell through the current estimate) searched for
    in ``tgt`` within ``+-radius`` px of its cell.

    Args:
        templates: ``(K, P, P)`` float32 (:func:`_sample`); a template with a NaN is skipped.
        tgt: ``(h, w)`` float32.
        cells: ``(K, 2)`` the cells' top-left corners (x, y); each search window must lie inside ``tgt``.
    Returns:
        ``(centres (M, 2), shifts (M, 2), weights (M,))`` float64 for the M cells with a clear
        peak: the cell centre in the target, where the template is relative to it, and the
        shift's precision (the peak's curvature over ``1 - peak``: sharp, strong peaks count more).
    """
    min_ncc = MIN_PATCH_NCC if min_ncc is None else min_ncc
    n = 2 * radius + 1
    K = len(templates)
    patch = templates.shape[1] if K else 0
    scores = np.empty((K, n, n), np.float32)
    peaks = np.full((K, 3), np.nan)  # (peak, x, y); NaN for a template not searched
    for k in np.flatnonzero(np.isfinite(templates).all(axis=(1, 2))):
        x0, y0 = cells[k]
        win = tgt[y0 - radius : y0 + patch + radius, x0 - radius : x0 + patch + radius]
        scores[k] = cv2.matchTemplate(win, templates[k], cv2.TM_CCOEFF_NORMED)
        _, peak, _, (px, py) = cv2.minMaxLoc(scores[k])
        peaks[k] = peak, px, py
    peak = peaks[:, 0]
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(peak) & (peak >= min_ncc)
    px, py = peaks[keep, 1].astype(int), peaks[keep, 2].astype(int)
    inner = (px > 0) & (px < n - 1) & (py > 0) & (py < n - 1)
    idx, px, py = np.flatnonzero(keep)[inner], px[inner], py[inner]
    if len(idx) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    r = scores[idx].astype(np.float64)
    at = lambda dy, dx: r[np.arange(len(idx)), py + dy, px + dx]  # noqa: E731
    left, right, up, down, mid = at(0, -1), at(0, 1), at(-1, 0), at(1, 0), peak[idx]
    curv = np.minimum(2 * mid - left - right, 2 * mid - up - down)
    centres = cells[idx] + 0.5 * (patch - 1)
    shifts = np.stack([px + _vertex(left, mid, right) - radius, py + _vertex(up, mid, down) - radius], axis=1)
    weights = np.maximum(curv, 0.0) / np.maximum(1.0 - mid, 1e-3)
    return centres.astype(np.float64), shifts, weights


def _weighted_fit(p: np.ndarray, q: np.ndarray, w: np.ndarray) -> np.ndarray | None:
    """The homography ``q ~ D p`` minimising the weighted algebraic error (``(N, 2)`` points, ``(N,)``
    weights, coordinates normalised first): ``(3, 3)`` or None when singular."""
    mu, sc = p.mean(axis=0), np.sqrt(2.0) / max(float(np.mean(np.linalg.norm(p - p.mean(axis=0), axis=1))), 1e-9)
    T = np.array([[sc, 0, -sc * mu[0]], [0, sc, -sc * mu[1]], [0, 0, 1.0]])
    pn, qn = (p - mu) * sc, (q - mu) * sc
    x, y, u, v = pn[:, 0], pn[:, 1], qn[:, 0], qn[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    A = np.concatenate([np.stack([x, y, one, zero, zero, zero, -u * x, -u * y], 1),
                        np.stack([zero, zero, zero, x, y, one, -v * x, -v * y], 1)])
    b = np.concatenate([u, v])
    sw = np.sqrt(np.concatenate([w, w]))
    h, *_ = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)
    Dn = np.append(h, 1.0).reshape(3, 3)
    D = np.linalg.inv(T) @ Dn @ T
    return geo.normalize(D) if np.all(np.isfinite(D)) else None


def _fit(centres: np.ndarray, shifts: np.ndarray, weights: np.ndarray, threshold: float):
    """The residual homography ``tgt_D_warped`` of the matches: MAGSAC++ separates inliers from
    outliers, then a weighted least-squares fit on the inliers (weights: each shift's precision,
    times a Cauchy weight of its residual). ``(D, inlier mask)`` or ``(None, None)``."""
    if len(centres) < 4:
        return None, None
    targets = centres + shifts
    D, inl = cv2.findHomography(centres, targets, cv2.USAC_MAGSAC, threshold, maxIters=1000, confidence=0.999)
    if D is None or D.shape != (3, 3) or not np.all(np.isfinite(D)) or abs(D[2, 2]) < 1e-12:
        return None, None
    inl = inl.ravel().astype(bool)
    if inl.sum() >= 8:
        p, q, w = centres[inl], targets[inl], weights[inl]
        for _ in range(3):
            res = np.linalg.norm(geo.project(D, p) - q, axis=1)
            D_new = _weighted_fit(p, q, w / (1.0 + (res / (0.5 * threshold)) ** 2))
            if D_new is None:
                break
            D = D_new
    return geo.normalize(D), inl


def _corner_shift(H_a, H_b, w: int, h: int) -> float:
    c = geo.image_corners(h, w)
    return float(np.max(np.linalg.norm(geo.project(H_a, c) - geo.project(H_b, c), axis=1)))


def _prefilter(g: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(g, (0, 0), PREFILTER_SIGMA) if PREFILTER_SIGMA > 0 else g


def refine_fullres(src_img, tgt_img, tgt_H_src, *, max_side: int = MAX_SIDE, patch: int | None = None,
                   max_patches: int | None = None, max_shift_px: float | None = None,
                   start_error_px: float | None = None, ncc_tolerance: float = 0.0) -> FullresResult:
    """Refine ``tgt_H_src`` at the images' own resolution (see the module's docstring), with a guard.

    Args:
        src_img, tgt_img: the images at their own size (any layout ``to_rgb_float`` takes, or
            ``(h, w)`` float32 gray in [0, 1]).
        tgt_H_src: ``(3, 3)`` the start, in the images' own pixels.
        max_side: long-side cap of the working copies.
        patch, max_patches: cell side (px at each level) and how many cells at most per level.
        max_shift_px: the divergence limit, target pixels; None = :data:`MAX_SHIFT_MODEL_PX`
            scaled from 128 to the target's long side.
        start_error_px: the start's expected worst corner error, px of the network's 128 frame,
            which the coarsest level's search covers; None = :data:`START_ERROR_MODEL_PX`.
        ncc_tolerance: the guard keeps the start only when the cell agreement goes down by more
            than this (0 = any drop).
    Returns:
        a :class:`FullresResult`; its ``tgt_H_src`` is the start whenever ``refined`` is False.
    """
    t0 = time.perf_counter()
    patch = PATCH if patch is None else int(patch)
    max_patches = MAX_PATCHES if max_patches is None else int(max_patches)
    with np.errstate(all="ignore"):  # a singular start is refused below, not warned about
        H0 = geo.normalize(np.asarray(tgt_H_src, np.float64))
    src_wh, tgt_wh = _wh(np.asarray(src_img)), _wh(np.asarray(tgt_img))
    src_g, _ = gray_float(src_img, max_side)
    tgt_g, _ = gray_float(tgt_img, max_side)
    if max_shift_px is None:
        max_shift_px = MAX_SHIFT_MODEL_PX * max(tgt_wh) / 128.0
    start_error_px = START_ERROR_MODEL_PX if start_error_px is None else float(start_error_px)
    stats = {}

    def done(H, refined, status, detail, **kw):
        if not refined:
            log.debug("full-resolution refinement not kept: %s", detail)
        return FullresResult(H, refined, status, detail, elapsed_ms=(time.perf_counter() - t0) * 1000.0,
                             **stats, **kw)

    if not geo.is_proper(H0, src_wh):
        return done(H0, False, "failed", "the start is not a usable homography")
    factors = level_factors(max(src_g.shape + tgt_g.shape), MIN_LEVEL_SIDE)
    runs = []  # (factor, radius)
    for k, f in enumerate(factors):
        if k == 0:
            side = max(tgt_g.shape) * f
            runs.append((f, max(FINE_RADIUS, int(np.ceil(start_error_px * side / 128.0)))))
        else:
            runs.append((f, FINE_RADIUS))
    runs.append((1.0, LAST_RADIUS))

    H = H0
    pyramid, textures = {}, {}
    k, extra = 0, 0
    while k < len(runs):
        f, radius = runs[k]
        if f not in pyramid:
            s = src_g if f == 1.0 else cv2.resize(src_g, _scaled(src_g, f), interpolation=cv2.INTER_AREA)
            t = tgt_g if f == 1.0 else cv2.resize(tgt_g, _scaled(tgt_g, f), interpolation=cv2.INTER_AREA)
            pyramid[f] = (_prefilter(s), _prefilter(t))
        s, t = pyramid[f]
        last = k == len(runs) - 1
        k += 1
        cell = patch if f == 1.0 else COARSE_PATCH
        if f not in textures:
            textures[f] = _texture(t, cell)
        Hl = geo.resize_H(H, src_wh, _wh(s), tgt_wh, _wh(t))
        src_H_tgt = geo.invert(Hl)
        cells = _cells(textures[f], cell, radius, _wh(t), _wh(s), src_H_tgt, max_patches)
        centres, shifts, weights = match_patches(_sample(s, src_H_tgt, cells, cell), t, cells, radius)
        stats = {"patches": len(centres), "inliers": 0, "inlier_fraction": 0.0, "residual_px": None}
        D, inl = _fit(centres, shifts, weights, FIT_THRESHOLD_PX)
        n_in = 0 if D is None else int(inl.sum())
        if D is not None:
            res = np.linalg.norm(geo.project(D, centres[inl]) - (centres[inl] + shifts[inl]), axis=1)
            stats.update(inliers=n_in, inlier_fraction=n_in / len(centres),
                         residual_px=float(np.sqrt(np.mean(res ** 2))) * tgt_wh[0] / _wh(t)[0])
        enough = D is not None and n_in >= MIN_INLIERS and n_in >= MIN_INLIER_FRACTION * len(centres)
        if extra and not enough:
            stats = kept_stats
            break  # a further run at the working size lost its support: the run before it stands
        if not enough:
            if not last:
                continue  # a coarse level without enough support: the finer ones may have it
            why = ("too few matched cells" if D is None else f"too few inliers ({n_in} of {len(centres)} matched cells)")
            return done(H0, False, "failed",
                        f"{why} at 1/{round(1 / f)}; {len(cells)} textured cells in the overlap",
                        levels=len(factors))
        H_new = geo.resize_H(geo.compose(D, Hl), _wh(s), src_wh, _wh(t), tgt_wh)
        if not geo.is_proper(H_new, src_wh):
            if extra:
                stats = kept_stats
                break
            if not last:
                continue
            return done(H0, False, "failed", "the fit gave a degenerate warp", levels=len(factors))
        step = _corner_shift(H, H_new, *src_wh)
        H = H_new
        support, kept_stats = centres[inl], dict(stats)  # the last run is at the working size: target pixels
        # The finest level runs again while its update still moves a corner: NCC's subpixel peak is
        # least biased near a zero shift, so the answer converges where the residual shifts vanish.
        if last and step > CONVERGED_PX * tgt_wh[0] / _wh(t)[0] and extra < MAX_EXTRA_RUNS:
            runs.append((1.0, LAST_RADIUS))
            extra += 1

    # The last step: the estimate moved to the best photometric agreement of the inlier cells, all
    # their pixels at once; kept only where neither that agreement nor the one on the target's
    # textured cells (:func:`agreement`: a few inlier cells must not pull the rest off) goes down.
    s, t = pyramid[1.0]
    to_work = lambda H_: geo.resize_H(H_, src_wh, _wh(s), tgt_wh, _wh(t))  # noqa: E731
    on_support = lambda H_: cell_agreement(s, t, to_work(H_), support, patch)  # noqa: E731
    after = on_support(H)  # the answer's agreement on the inlier cells, which the guard checks below
    cells = np.round(support - 0.5 * (patch - 1)).astype(int)
    H_polished = polish(s, t, to_work(H), cells, patch)
    if H_polished is not None:
        H_polished = geo.resize_H(H_polished, _wh(s), src_wh, _wh(t), tgt_wh)
        polished = on_support(H_polished)
        if polished >= after:
            # agreement(src_g, tgt_g, .), on the finest level's own prefiltered images and texture.
            centres = _agreement_centres(t, textures[1.0] if patch == PATCH else _texture(t, PATCH), PATCH,
                                         MAX_PATCHES)
            if cell_agreement(s, t, to_work(H_polished), centres, PATCH) >= cell_agreement(s, t, to_work(H), centres,
                                                                                          PATCH):
                H, after = H_polished, polished
    shift = _corner_shift(H0, H, *src_wh)
    if shift > max_shift_px:
        return done(H0, False, "diverged", f"a corner moved {shift:.1f} px (limit {max_shift_px:.1f} px)",
                    shift_px=shift, levels=len(factors))
    # The guard's photometric check, where the static scene has texture: the inlier cells of the
    # last run (things that moved are outliers there, so they cannot vote for a worse answer).
    before = on_support(H0)
    if after < before - ncc_tolerance:
        return done(H0, False, "worse", f"agreement went down (cell ncc {before:.4f} -> {after:.4f})",
                    ncc_before=before, ncc_after=after, shift_px=shift, levels=len(factors))
    return done(H, True, "ok", f"cell ncc {before:.4f} -> {after:.4f}, {stats['inliers']} of {stats['patches']} "
                f"cells inliers, corners moved up to {shift:.2f} px", ncc_before=before, ncc_after=after,
                shift_px=shift, levels=len(factors))


def polish(src: np.ndarray, tgt: np.ndarray, tgt_H_src, cells: np.ndarray, patch: int,
           iters: int | None = None) -> np.ndarray | None:
    """``tgt_H_src`` moved to the best agreement of the given target cells: Gauss-Newton on its 8
    parameters over all the cells' pixels, each cell normalised to zero mean and unit norm (its
    own gain and offset, as NCC), a Cauchy weight on each cell's residual.

    The cells' shifts are each measured on ``patch**2`` pixels and fitted afterwards; here every
    pixel's gradient counts in one least-squares step, which is what the finest precision needs.

    Args:
        src, tgt: ``(h, w)`` float32 gray, the frame of ``tgt_H_src``.
        cells: ``(K, 2)`` int top-left corners (x, y) of ``patch``-cells in ``tgt`` (the fit's inliers).
        iters: at most this many steps (None = :data:`POLISH_ITERS`).
    Returns:
        ``(3, 3)`` float64, or None with fewer than :data:`MIN_INLIERS` usable cells or a singular step.
    """
    iters = POLISH_ITERS if iters is None else int(iters)
    h, w = tgt.shape
    cells = np.asarray(cells, int).reshape(-1, 2)
    ok = (cells[:, 0] >= 1) & (cells[:, 1] >= 1) & (cells[:, 0] + patch + 1 <= w) & (cells[:, 1] + patch + 1 <= h)
    cells = cells[ok]
    K = len(cells)
    if K < MIN_INLIERS:
        return None
    T = _crop_cells(tgt, cells, patch).astype(np.float64).reshape(K, -1)
    T -= T.mean(axis=1, keepdims=True)
    T /= np.maximum(np.sqrt((T * T).sum(axis=1, keepdims=True)), 1e-12)
    # Target pixel coordinates, normalised to about [-1, 1] for a well-conditioned step.
    yy, xx = np.mgrid[0:patch, 0:patch]
    sc = 2.0 / max(w, h)
    N = np.array([[sc, 0, -sc * 0.5 * (w - 1)], [0, sc, -sc * 0.5 * (h - 1)], [0, 0, 1.0]])
    xn = ((cells[:, 0, None, None] + xx).reshape(K, -1) - 0.5 * (w - 1)) * sc
    yn = ((cells[:, 1, None, None] + yy).reshape(K, -1) - 0.5 * (h - 1)) * sc
    src_H_tgt = geo.invert(np.asarray(tgt_H_src, np.float64))
    for _ in range(iters):
        # The source seen at the cells (one pixel wider, for its gradient in target pixels).
        ext = _sample(src, src_H_tgt, cells - 1, patch + 2).astype(np.float64)
        usable = np.isfinite(ext).reshape(K, -1).all(axis=1)
        if usable.sum() < MIN_INLIERS:
            return None
        ext[~usable] = 0.0
        S = ext[:, 1:-1, 1:-1].reshape(K, -1)
        gx = (0.5 / sc) * (ext[:, 1:-1, 2:] - ext[:, 1:-1, :-2]).reshape(K, -1)
        gy = (0.5 / sc) * (ext[:, 2:, 1:-1] - ext[:, :-2, 1:-1]).reshape(K, -1)
        # d(source value) / d(the 8 parameters of a small homography applied to the target frame).
        radial = gx * xn + gy * yn
        # (8 parameters, K cells, pixels): each parameter's column contiguous, for the products below.
        J = np.stack([gx * xn, gx * yn, gx, gy * xn, gy * yn, gy, -xn * radial, -yn * radial])
        S = S - S.mean(axis=1, keepdims=True)
        J -= J.mean(axis=2, keepdims=True)
        norm = np.maximum(np.sqrt((S * S).sum(axis=1)), 1e-12)
        S, J = S / norm[:, None], J / norm[:, None]
        r = T - S
        e = (r * r).sum(axis=1)
        weight = usable / (1.0 + (e / (3.0 * median(e[usable]) + 1e-12)) ** 2)
        # The weighted normal equations as two matrix products (BLAS; einsum would loop).
        WJ = (J * weight[:, None]).reshape(8, -1)
        A = WJ @ J.reshape(8, -1).T
        b = WJ @ r.reshape(-1)
        try:
            p = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return None
        step_H = np.array([[1 + p[0], p[1], p[2]], [p[3], 1 + p[4], p[5]], [p[6], p[7], 1.0]])
        new = geo.normalize(src_H_tgt @ np.linalg.inv(N) @ step_H @ N)
        if not np.all(np.isfinite(new)):
            return None
        step = _corner_shift(src_H_tgt, new, w, h)
        src_H_tgt = new
        if step < POLISH_STEP_PX:
            break
    return geo.invert(src_H_tgt)


def agreement(src: np.ndarray, tgt: np.ndarray, tgt_H_src, patch: int = PATCH, max_cells: int = MAX_PATCHES) -> float:
    """How well ``tgt_H_src`` explains the pair, comparable between estimates: the mean NCC
    (:func:`cell_agreement`, prefiltered) over one fixed set of cells, the target's most textured
    (at most ``max_cells``, spread), whatever the estimate; a cell that the estimate maps outside the
    source counts as 0. ``src``, ``tgt``: ``(h, w)`` float32 gray, the frame of ``tgt_H_src``."""
    s, t = _prefilter(src), _prefilter(tgt)
    return cell_agreement(s, t, tgt_H_src, _agreement_centres(t, _texture(t, patch), patch, max_cells), patch)


def _agreement_centres(tgt: np.ndarray, texture: np.ndarray, patch: int, max_cells: int) -> np.ndarray:
    """:func:`agreement`'s cells: ``(K, 2)`` centres of the ``patch``-cells of ``tgt`` (prefiltered)
    with the most ``texture`` (:func:`_texture` of it), at most ``max_cells``, spread."""
    return _cells(texture, patch, 0, _wh(tgt), None, None, max_cells) + 0.5 * (patch - 1)


def cell_agreement(src: np.ndarray, tgt: np.ndarray, tgt_H_src, centres: np.ndarray, patch: int) -> float:
    """The mean NCC between ``src`` seen through ``tgt_H_src`` and ``tgt`` over the ``patch``-cells
    centred at ``centres`` (``(K, 2)``, target pixels); a cell outside either image counts as 0."""
    h, w = tgt.shape
    if len(centres) == 0:
        return 0.0
    cells = np.round(np.asarray(centres) - 0.5 * (patch - 1)).astype(int)
    a = _sample(src, geo.invert(np.asarray(tgt_H_src, np.float64)), cells, patch).reshape(len(cells), -1)
    inside = (cells[:, 0] >= 0) & (cells[:, 1] >= 0) & (cells[:, 0] + patch <= w) & (cells[:, 1] + patch <= h)
    inside &= np.isfinite(a).all(axis=1)
    if not inside.any():
        return 0.0
    b = _crop_cells(tgt, cells[inside], patch).astype(np.float64).reshape(int(inside.sum()), -1)
    a = a[inside].astype(np.float64)
    a -= a.mean(axis=1, keepdims=True)
    b -= b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    values = np.where(den > 1e-12, (a * b).sum(axis=1) / np.maximum(den, 1e-300), 0.0)
    return float(values.sum() / len(cells))


def _scaled(g: np.ndarray, f: float) -> tuple[int, int]:
    h, w = g.shape
    return max(1, round(w * f)), max(1, round(h * f))
