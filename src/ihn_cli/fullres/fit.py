"""The robust fit: the cells' shifts -> one residual homography, outliers (things that moved) out.

The shifts become correspondences ``warped-frame centre -> centre + shift``; MAGSAC++
(``cv2.USAC_MAGSAC``) separates the inliers from the outliers (cells on people, cars: they disagree
with the rest), then a weighted least-squares fit on the inliers (:func:`ihn_cli.geometry.weighted_dlt`)
gives the residual homography ``D``, which the driver composes onto the estimate.

Conventions are :mod:`ihn_cli.geometry`'s: pixel centres at integer coordinates; points ``(x, y)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import geometry as geo

__all__ = ["FIT_THRESHOLD_PX", "MIN_INLIERS", "MIN_INLIER_FRACTION", "fit", "enough_support"]

#: MAGSAC++'s threshold, px of the level.
FIT_THRESHOLD_PX = 1.0
#: A fit counts with at least this many inliers, and this share of the cells matched.
MIN_INLIERS = 12
MIN_INLIER_FRACTION = 0.3


def fit(centres: np.ndarray, shifts: np.ndarray, weights: np.ndarray, threshold: float = FIT_THRESHOLD_PX):
    """The residual homography ``tgt_D_warped`` of the matches.

    Args:
        centres, shifts: ``(M, 2)`` float64, the cells' centres in the warped frame and where each
            is found relative to it (:func:`ihn_cli.fullres.matching.match_patches`).
        weights: ``(M,)`` each shift's precision.
        threshold: MAGSAC++'s, px.
    Returns:
        ``(D (3, 3) float64, inliers (M,) bool)``, or ``(None, None)`` with fewer than 4 matches or
        no usable fit. On the inliers (at least 8 of them) the fit is weighted least squares, each
        shift's precision times a Cauchy weight of its residual, three rounds.
    """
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
            D_new = geo.weighted_dlt(p, q, w / (1.0 + (res / (0.5 * threshold)) ** 2))
            if D_new is None:
                break
            D = D_new
    return geo.normalize(D), inl


def enough_support(n_inliers: int, n_matched: int) -> bool:
    """Whether a fit with ``n_inliers`` of ``n_matched`` cells counts (:data:`MIN_INLIERS`,
    :data:`MIN_INLIER_FRACTION`)."""
    return n_inliers >= MIN_INLIERS and n_inliers >= MIN_INLIER_FRACTION * n_matched
