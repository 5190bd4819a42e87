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
    "ASIFT",
    "ASIFT_VIEW_FEATURES",
    "ASIFT_MAX_SIDE",
    "to_gray8",
    "match",
    "fit_homography",
]

#: Detectors: SIFT (OpenCV's defaults, L2 matching), ORB (Hamming matching), ``sift-dense``:
#: SIFT keeping the weaker extrema too (contrast threshold :data:`DENSE_CONTRAST`, OpenCV's default
#: 0.04), for blurred, low-contrast or small images where the default finds too few, and ``asift``:
#: affine-simulated SIFT (``cv2.AffineFeature`` over SIFT, :data:`ASIFT`), for views of a plane
#: from strongly different angles, on copies of at most :data:`ASIFT_MAX_SIDE` px.
KINDS = ("sift", "orb", "sift-dense", "asift")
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
#: ``cv2.AffineFeature``'s settings: the image as it is and tilted by ``tiltStep ** k`` for
#: k = 1 .. maxTilt (1.41 and 2: a camera turned by 45 and 60 degrees), each tilt at rotations
#: ``rotateStepBase / tilt`` degrees apart: 10 simulated views of each image. As both images are
#: simulated, views up to a tilt of 4 apart meet. A third tilt (2.83) doubles the cost and solved
#: no more wide-baseline pairs (``ihn compare --protocol wide``).
ASIFT = {"maxTilt": 2, "minTilt": 0, "tiltStep": 2 ** 0.5, "rotateStepBase": 72.0}
#: SIFT keypoints kept per simulated view (the strongest): the brute-force matching of all of
#: them (tens of thousands an image) would cost minutes a pair.
ASIFT_VIEW_FEATURES = 1000
#: ASIFT's cost grows with the image's area times the simulated views: it runs on copies of at
#: most this long side, its points given back in the images' own pixels.
ASIFT_MAX_SIDE = 1000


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
    if kind == "asift":
        return cv2.AffineFeature.create(cv2.SIFT_create(nfeatures=ASIFT_VIEW_FEATURES), **ASIFT), cv2.NORM_L2
    raise ValueError(f"unknown feature kind {kind!r} (one of {', '.join(KINDS)})")


def _detect(detector, gray, max_side):
    """Keypoint positions ``(K, 2)`` float32 in ``gray``'s pixels and descriptors, detected on a copy
    of at most ``max_side`` px (area average; None: as it is)."""
    h, w = gray.shape[:2]
    scale = 1.0 if max_side is None else min(1.0, max_side / max(h, w))
    small = gray if scale == 1.0 else cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))),
                                                 interpolation=cv2.INTER_AREA)
    kp, des = detector.detectAndCompute(small, None)
    pts = np.float32([k.pt for k in kp]).reshape(-1, 2)
    if small is not gray:  # pixel centres: x = (x' + 0.5) * w / w' - 0.5
        sx, sy = w / small.shape[1], h / small.shape[0]
        pts = (pts + 0.5) * np.float32([sx, sy]) - 0.5
    return pts, des


def match(src_gray, tgt_gray, kind: str = "sift", ratio: float = RATIO):
    """Ratio-test matches between two ``(h, w)`` uint8 gray images (``kind`` one of :data:`KINDS`;
    a match is kept when its distance is below ``ratio`` times the second best's).

    Returns:
        ``(src_pts (M, 2), tgt_pts (M, 2))`` float32 pixel positions, M >= 4, or None when fewer
        than :data:`MIN_MATCHES` pass the ratio test.
    """
    detector, norm = _detector(kind)
    max_side = ASIFT_MAX_SIDE if kind == "asift" else None
    kp_s, des_s = _detect(detector, src_gray, max_side)
    kp_t, des_t = _detect(detector, tgt_gray, max_side)
    if des_s is None or des_t is None or len(kp_s) < MIN_MATCHES or len(kp_t) < 2:
        return None
    knn = cv2.BFMatcher(norm).knnMatch(des_s, des_t, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < MIN_MATCHES:
        return None
    src_pts = kp_s[[m.queryIdx for m in good]]
    tgt_pts = kp_t[[m.trainIdx for m in good]]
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
