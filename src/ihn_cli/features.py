"""Feature matches and a robust homography from them: SIFT or ORB, Lowe's ratio test, RANSAC or MAGSAC++.

One implementation for both users: the classical baselines (:mod:`ihn_cli.evaluate.baselines`,
on the images as they are) and the feature-based start before the network
(:func:`ihn_cli.refine.feature_init`, on copies shrunk to at most 1024 px).

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel it shows, pixel centres at integer coordinates (OpenCV's keypoints need no shift).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from . import geometry as geo

__all__ = [
    "KINDS",
    "FITS",
    "RATIO",
    "RANSAC_REPROJ_PX",
    "RANSAC_MAX_ITERS",
    "RANSAC_CONFIDENCE",
    "ORB_FEATURES",
    "MIN_MATCHES",
    "to_gray8",
    "match",
    "fit_homography",
]

#: Detectors: SIFT (OpenCV's defaults, L2 matching), ORB (Hamming matching) and ``sift-dense``:
#: SIFT keeping the weaker extrema too (contrast threshold :data:`DENSE_CONTRAST`, OpenCV's default
#: 0.04), for blurred, low-contrast or small images where the default finds too few.
KINDS = ("sift", "orb", "sift-dense")
#: Robust fits: ``cv2.findHomography``'s method.
FITS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}

# One set of settings for every user, so that a baseline's answer and the feature start's are the
# same estimator: Lowe's ratio 0.75 (his paper's choice, which drops most false matches and keeps
# nearly all true ones) and OpenCV's own findHomography defaults (3 px, 2000 iterations, 0.995).
RATIO = 0.75
RANSAC_REPROJ_PX = 3.0  # inlier threshold, px of the images the features were detected on
RANSAC_MAX_ITERS = 2000
RANSAC_CONFIDENCE = 0.995
ORB_FEATURES = 2000  # keypoints per image (OpenCV's default: 500)
MIN_MATCHES = 4  # a homography needs 4 correspondences
DENSE_CONTRAST = 0.02


def to_gray8(img) -> np.ndarray:
    """Any image array (:func:`ihn_cli.imageio.to_uint8_rgb`'s layouts) -> ``(h, w)`` uint8 gray."""
    from .imageio import to_uint8_rgb

    return cv2.cvtColor(to_uint8_rgb(img), cv2.COLOR_RGB2GRAY)


@functools.lru_cache(maxsize=None)
def _detector(kind: str):
    # Created once: the detectors keep no state between calls.
    if kind == "sift":
        return cv2.SIFT_create(), cv2.NORM_L2
    if kind == "orb":
        return cv2.ORB_create(nfeatures=ORB_FEATURES), cv2.NORM_HAMMING
    if kind == "sift-dense":
        return cv2.SIFT_create(contrastThreshold=DENSE_CONTRAST), cv2.NORM_L2
    raise ValueError(f"unknown feature kind {kind!r} (sift or orb)")


def match(src_gray, tgt_gray, kind: str = "sift", ratio: float = RATIO):
    """Ratio-test matches between two ``(h, w)`` uint8 gray images (``kind`` one of :data:`KINDS`;
    a match is kept when its distance is below ``ratio`` times the second best's).

    Returns:
        ``(src_pts (M, 2), tgt_pts (M, 2))`` float32 pixel positions, M >= 4, or None when fewer
        than :data:`MIN_MATCHES` pass the ratio test.
    """
    detector, norm = _detector(kind)
    kp_s, des_s = detector.detectAndCompute(src_gray, None)
    kp_t, des_t = detector.detectAndCompute(tgt_gray, None)
    if des_s is None or des_t is None or len(kp_s) < MIN_MATCHES or len(kp_t) < 2:
        return None
    knn = cv2.BFMatcher(norm).knnMatch(des_s, des_t, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < MIN_MATCHES:
        return None
    src_pts = np.float32([kp_s[m.queryIdx].pt for m in good])
    tgt_pts = np.float32([kp_t[m.trainIdx].pt for m in good])
    return src_pts, tgt_pts


def fit_homography(matches, src_wh, method: str = "ransac") -> tuple[np.ndarray | None, int]:
    """The robust homography of ``matches`` (from :func:`match`, or None).

    Args:
        matches: ``(src_pts, tgt_pts)`` or None; src_wh: the source's ``(w, h)`` in the same pixels.
        method: a key of :data:`FITS`.
    Returns:
        ``(tgt_H_src (3, 3) float64 normalised, inliers)``; ``(None, inliers)`` when there is no
        model or it is not a usable estimate for the source (:func:`ihn_cli.geometry.homography_defect`).
    """
    if matches is None:
        return None, 0
    H, inl = cv2.findHomography(matches[0], matches[1], FITS[method], RANSAC_REPROJ_PX,
                                maxIters=RANSAC_MAX_ITERS, confidence=RANSAC_CONFIDENCE)
    inliers = int(inl.sum()) if inl is not None else 0
    if H is None or not geo.is_proper(H, src_wh):
        return None, inliers
    return geo.normalize(H), inliers
