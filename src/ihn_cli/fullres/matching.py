"""Matching the cells: each cell of the warped source searched for in the target, to subpixel.

A cell's template (the source seen at a target cell through the current estimate) is compared
with the target within ``+-radius`` px (``cv2.matchTemplate``, ``TM_CCOEFF_NORMED``: insensitive
to gain and offset, hence to lighting and, locally, to gamma); the peak, refined to subpixel by a
parabola through its neighbours, is the cell's residual shift. A peak that is weak or on the
window's edge drops the cell; so does, in the wide searches from a doubtful start, one that is
not unique (another local maximum nearly as high: a repetitive pattern, where the window holds
more than one period and the estimate could lock onto the wrong one).

Conventions are :mod:`ihn_cli.geometry`'s: pixel centres at integer coordinates; cells named by
their top-left pixel ``(x, y)``.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["AMBIGUOUS_NCC", "AMBIGUOUS_PX", "MIN_PATCH_NCC", "subpixel_vertex", "second_peak",
           "match_patches"]

#: A cell's NCC peak must reach this to count.
MIN_PATCH_NCC = 0.6
#: With ``unique``, a cell's peak must also be higher by more than AMBIGUOUS_NCC than any other
#: local maximum of its window at least AMBIGUOUS_PX px from it.
AMBIGUOUS_NCC = 0.02
AMBIGUOUS_PX = 3
_KERNEL = np.ones((3, 3), np.uint8)


def second_peak(scores: np.ndarray, px: int, py: int) -> float:
    """The highest local maximum (of its 3 x 3 neighbourhood) of ``scores`` ``(n, n)`` at least
    :data:`AMBIGUOUS_PX` px (either axis) from the peak ``(px, py)``; -inf where there is none."""
    local = scores >= cv2.dilate(scores, _KERNEL)
    y0, x0 = max(0, py - AMBIGUOUS_PX + 1), max(0, px - AMBIGUOUS_PX + 1)
    local[y0 : py + AMBIGUOUS_PX, x0 : px + AMBIGUOUS_PX] = False
    return float(scores[local].max()) if local.any() else -np.inf


def subpixel_vertex(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The vertices of the parabolas through ``(-1, a), (0, b), (1, c)`` (arrays), clipped to +-0.5;
    0 where the parabola has no maximum."""
    den = a - 2.0 * b + c
    with np.errstate(all="ignore"):
        return np.where(den >= 0, 0.0, np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def match_patches(templates: np.ndarray, tgt: np.ndarray, cells: np.ndarray, radius: int,
                  min_ncc: float | None = None, unique: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each template (the source seen at a target cell through the current estimate) searched for
    in ``tgt`` within ``+-radius`` px of its cell.

    Args:
        templates: ``(K, P, P)`` float32 (:func:`ihn_cli.fullres.cells.sample`); a template with a NaN is skipped.
        tgt: ``(h, w)`` float32.
        cells: ``(K, 2)`` the cells' top-left corners (x, y); each search window must lie inside ``tgt``.
        unique: also drop a cell whose peak is not unique (:data:`AMBIGUOUS_NCC`, :func:`second_peak`).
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
        if unique and peak >= min_ncc and second_peak(scores[k], px, py) >= peak - AMBIGUOUS_NCC:
            continue  # not unique: dropped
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
    shifts = np.stack([px + subpixel_vertex(left, mid, right) - radius, py + subpixel_vertex(up, mid, down) - radius],
                      axis=1)
    weights = np.maximum(curv, 0.0) / np.maximum(1.0 - mid, 1e-3)
    return centres.astype(np.float64), shifts, weights
