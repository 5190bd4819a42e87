"""The classical baselines (OpenCV, fixed settings).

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

Fewer than 4 matches after the ratio test, or no usable model (:func:`ihn_cli.geometry.homography_defect`:
finite, invertible, the whole source in front of the horizon, not mirrored, not collapsed), returns None.
"""

from __future__ import annotations

import functools
from typing import Callable

import cv2
import numpy as np

from .. import geometry as geo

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
]

RATIO = 0.75  # Lowe's ratio test
RANSAC_REPROJ_PX = 3.0  # inlier threshold, source -> target reprojection, px
RANSAC_MAX_ITERS = 2000
RANSAC_CONFIDENCE = 0.995
ORB_FEATURES = 2000
MIN_MATCHES = 4  # a homography needs 4 correspondences


def _gray(img) -> np.ndarray:
    """Any image array -> ``(h, w)`` uint8 gray."""
    from ..imageio import to_uint8_rgb

    return cv2.cvtColor(to_uint8_rgb(img), cv2.COLOR_RGB2GRAY)


@functools.lru_cache(maxsize=None)
def _detector(kind: str):
    # Created once: the detectors keep no state between calls.
    if kind == "sift":
        return cv2.SIFT_create(), cv2.NORM_L2
    return cv2.ORB_create(nfeatures=ORB_FEATURES), cv2.NORM_HAMMING


def _matches(kind: str, src_img, tgt_img):
    """Ratio-test matches: ``(src_pts (M, 2), tgt_pts (M, 2))`` float32, or None when fewer than 4."""
    detector, norm = _detector(kind)
    kp_s, des_s = detector.detectAndCompute(_gray(src_img), None)
    kp_t, des_t = detector.detectAndCompute(_gray(tgt_img), None)
    if des_s is None or des_t is None or len(kp_s) < MIN_MATCHES or len(kp_t) < 2:
        return None
    knn = cv2.BFMatcher(norm).knnMatch(des_s, des_t, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    if len(good) < MIN_MATCHES:
        return None
    src_pts = np.float32([kp_s[m.queryIdx].pt for m in good])
    tgt_pts = np.float32([kp_t[m.trainIdx].pt for m in good])
    return src_pts, tgt_pts


def _fit(matches, method: int, src_shape) -> np.ndarray | None:
    """The homography of the matches, normalised, or None when there is none or it is not a usable
    estimate for the source (:func:`ihn_cli.geometry.homography_defect`)."""
    if matches is None:
        return None
    H, _ = cv2.findHomography(matches[0], matches[1], method, RANSAC_REPROJ_PX,
                              maxIters=RANSAC_MAX_ITERS, confidence=RANSAC_CONFIDENCE)
    h, w = src_shape[:2]
    if H is None or not geo.is_proper(H, (w, h)):
        return None
    return geo.normalize(H)


def sift_ransac(src_img, tgt_img) -> np.ndarray | None:
    """SIFT + ratio 0.75 + RANSAC (3 px, 2000 iterations, confidence 0.995): ``tgt_H_src`` or None."""
    return _fit(_matches("sift", src_img, tgt_img), cv2.RANSAC, np.shape(src_img))


def orb_ransac(src_img, tgt_img) -> np.ndarray | None:
    """ORB (2000 features) + Hamming ratio 0.75 + RANSAC as :func:`sift_ransac`: ``tgt_H_src`` or None."""
    return _fit(_matches("orb", src_img, tgt_img), cv2.RANSAC, np.shape(src_img))


def sift_magsac(src_img, tgt_img) -> np.ndarray | None:
    """SIFT + ratio 0.75 + MAGSAC++ (``cv2.USAC_MAGSAC``, 3 px, 2000 iterations, 0.995): ``tgt_H_src`` or None."""
    return _fit(_matches("sift", src_img, tgt_img), cv2.USAC_MAGSAC, np.shape(src_img))


#: Baseline name -> function ``(src_img, tgt_img) -> tgt_H_src or None``.
BASELINES: dict[str, Callable] = {"sift": sift_ransac, "orb": orb_ransac, "magsac": sift_magsac}
#: Baseline name -> the name shown in tables and plots.
BASELINE_LABELS = {"sift": "SIFT+RANSAC", "orb": "ORB+RANSAC", "magsac": "SIFT+MAGSAC++"}
