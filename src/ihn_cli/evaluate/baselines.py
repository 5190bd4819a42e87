"""The classical baselines (OpenCV, fixed settings: :mod:`ihn_cli.features`).

Every baseline is a function ``(src_img, tgt_img) -> tgt_H_src (3, 3) float64 or None``;
the images are converted to 8-bit gray first.

* ``sift``: SIFT+RANSAC. ``cv2.SIFT_create()`` (OpenCV defaults), brute-force L2 matching
  (``cv2.BFMatcher``, ``knnMatch`` k=2), Lowe's ratio test 0.75, then
  ``cv2.findHomography(method=cv2.RANSAC, ransacReprojThreshold=3.0, maxIters=2000,
  confidence=0.995)``.
* ``orb``: ORB+RANSAC. ``cv2.ORB_create(nfeatures=2000)`` (other settings OpenCV's defaults:
  8 levels, scale 1.2, FAST threshold 20, a 31 px border and patch), Hamming matching, k=2,
  ratio 0.75, the same RANSAC.
* ``magsac``: SIFT+MAGSAC++. The SIFT matches above, ``cv2.findHomography(method=
  cv2.USAC_MAGSAC, ransacReprojThreshold=3.0, maxIters=2000, confidence=0.995)``.
* ``asift``: ASIFT+MAGSAC++. Affine-simulated SIFT (``cv2.AffineFeature`` over
  ``cv2.SIFT_create(nfeatures=1000)``, tilts 1.41 and 2 at rotations ``72 / tilt`` degrees apart:
  :data:`ihn_cli.features.ASIFT`) on copies of at most 1000 px, the same matching and MAGSAC++:
  for views of a plane from strongly different angles, at many times SIFT's cost.

Fewer than 4 matches after the ratio test, or no usable model (:func:`ihn_cli.geometry.homography_defect`:
finite, invertible, the whole source in front of the horizon, not mirrored, not collapsed), returns None.
"""

from __future__ import annotations

import numpy as np

from .. import features as F
from ..features import MIN_MATCHES, ORB_FEATURES, RANSAC_CONFIDENCE, RANSAC_MAX_ITERS, RANSAC_REPROJ_PX, RATIO

__all__ = [
    "RATIO",
    "RANSAC_REPROJ_PX",
    "RANSAC_MAX_ITERS",
    "RANSAC_CONFIDENCE",
    "ORB_FEATURES",
    "MIN_MATCHES",
    "BASELINES",
    "BASELINE_LABELS",
    "sift_ransac",
    "orb_ransac",
    "sift_magsac",
    "asift_magsac",
]


def _estimate(kind: str, method: str, src_img, tgt_img) -> np.ndarray | None:
    """Features of ``kind`` on the images as they are (8-bit gray), fitted with ``method``."""
    matches = F.match(F.to_gray8(src_img), F.to_gray8(tgt_img), kind)
    h, w = np.shape(src_img)[:2]
    return F.fit_homography(matches, (w, h), method)[0]


def sift_ransac(src_img, tgt_img) -> np.ndarray | None:
    """SIFT + ratio 0.75 + RANSAC (3 px, 2000 iterations, confidence 0.995): ``tgt_H_src`` or None."""
    return _estimate("sift", "ransac", src_img, tgt_img)


def orb_ransac(src_img, tgt_img) -> np.ndarray | None:
    """ORB (2000 features) + Hamming ratio 0.75 + RANSAC as :func:`sift_ransac`: ``tgt_H_src`` or None."""
    return _estimate("orb", "ransac", src_img, tgt_img)


def sift_magsac(src_img, tgt_img) -> np.ndarray | None:
    """SIFT + ratio 0.75 + MAGSAC++ (``cv2.USAC_MAGSAC``, 3 px, 2000 iterations, 0.995): ``tgt_H_src`` or None."""
    return _estimate("sift", "magsac", src_img, tgt_img)


def asift_magsac(src_img, tgt_img) -> np.ndarray | None:
    """ASIFT (``features.ASIFT``, copies of at most 1000 px) + ratio 0.75 + MAGSAC++ as :func:`sift_magsac`:
    ``tgt_H_src`` or None."""
    return _estimate("asift", "magsac", src_img, tgt_img)


#: Baseline name -> function ``(src_img, tgt_img) -> tgt_H_src or None``.
BASELINES: dict = {"sift": sift_ransac, "orb": orb_ransac, "magsac": sift_magsac, "asift": asift_magsac}
#: Baseline name -> the name shown in tables and plots.
BASELINE_LABELS = {"sift": "SIFT+RANSAC", "orb": "ORB+RANSAC", "magsac": "SIFT+MAGSAC++", "asift": "ASIFT+MAGSAC++"}
