"""The last step of the full-resolution refinement: the estimate polished on all the pixels of the
inlier cells (Gauss-Newton on the homography's 8 parameters), the last fraction of a pixel that
the cells' separate shifts leave.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel to a target pixel;
pixel centres at integer coordinates; images ``(h, w)`` float32 gray.
"""

from __future__ import annotations

import numpy as np

from .. import geometry as geo
from .cells import crop_cells, median, sample
from .fit import MIN_INLIERS

__all__ = ["POLISH_ITERS", "POLISH_STEP_PX", "polish"]

#: At most POLISH_ITERS Gauss-Newton steps, until one moves a corner by less than POLISH_STEP_PX
#: px of the working size.
POLISH_ITERS = 10
POLISH_STEP_PX = 0.005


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
    T = crop_cells(tgt, cells, patch).astype(np.float64).reshape(K, -1)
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
        ext = sample(src, src_H_tgt, cells - 1, patch + 2).astype(np.float64)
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
        step = geo.corner_shift(src_H_tgt, new, (w, h))
        src_H_tgt = new
        if step < POLISH_STEP_PX:
            break
    return geo.invert(src_H_tgt)
