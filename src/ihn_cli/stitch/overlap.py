"""Which images overlap: SIFT features of reduced copies, matched between every two images.

The overlap search never assumes an order. Each image is read once at a reduced size (its long side
at most ``graph_side``), its SIFT features computed once, and every pair of images is matched with
Lowe's ratio test and one robust homography (:func:`ihn_cli.features.fit_homography`, the settings
of the feature baselines). A pair overlaps when the fit has enough inliers and the two images,
placed by it, share enough area. The estimates are re-expressed in the images' own pixels
(:func:`ihn_cli.geometry.resize_H`), as ``j_H_i``: image ``i``'s pixel -> image ``j``'s pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import features as F
from .. import geometry as geo

__all__ = [
    "GRAPH_SIDE",
    "MAX_NEIGHBOURS",
    "MIN_INLIERS",
    "MIN_INLIER_RATIO",
    "MIN_OVERLAP",
    "Candidate",
    "Features",
    "describe",
    "find_overlaps",
    "overlap_share",
]

#: The long side of the copies the overlap search works on, px.
GRAPH_SIDE = 800
#: A pair overlaps when its robust fit keeps at least this many matches ...
MIN_INLIERS = 12
#: ... and this share of the ratio-test matches (an unrelated image gives a few scattered ones).
MIN_INLIER_RATIO = 0.25
#: ... and the smaller of the two images, placed by the fit, covers at least this share of the other.
MIN_OVERLAP = 0.05
#: A pair is kept when it is among the this-many best (most inliers) of one of its two images: every
#: image keeps its closest neighbours and the graph its cycles, without aligning every pair of a
#: large set (Brown and Lowe's automatic panorama stitching keeps 6).
MAX_NEIGHBOURS = 4


@dataclass
class Features:
    """One image's SIFT keypoints on its reduced copy: ``pts (N, 2)`` float32, ``desc (N, 128)``
    float32, the copy's size ``small_wh`` and the image's own size ``full_wh`` (both ``(w, h)``)."""

    pts: np.ndarray
    desc: np.ndarray | None
    small_wh: tuple[int, int]
    full_wh: tuple[int, int]


@dataclass
class Candidate:
    """An overlapping pair found by features: ``j_H_i`` (3, 3) in the images' own pixels, the
    ratio-test matches and the fit's inliers, the overlap share (:func:`overlap_share`) and
    ``points`` (inliers, 2): the inliers' keypoints in image i's own pixels (where the scene both
    images show has texture)."""

    i: int
    j: int
    j_H_i: np.ndarray
    matches: int
    inliers: int
    overlap: float
    points: np.ndarray | None = None


def describe(small: np.ndarray, full_wh) -> Features:
    """SIFT on a reduced copy (any layout :func:`ihn_cli.features.to_gray8` takes), keeping the
    weaker extrema too (:data:`ihn_cli.features.DENSE_CONTRAST`): small tiles and narrow overlaps
    need every keypoint."""
    gray = F.to_gray8(small)
    kp, desc = cv2.SIFT_create(contrastThreshold=F.DENSE_CONTRAST).detectAndCompute(gray, None)
    pts = np.float32([k.pt for k in kp]).reshape(-1, 2)
    return Features(pts, desc, (gray.shape[1], gray.shape[0]), (int(full_wh[0]), int(full_wh[1])))


def overlap_share(j_H_i, wh_i, wh_j) -> float:
    """The area both images show, placed by ``j_H_i``, over the smaller image's area (0 when improper)."""
    if not geo.is_proper(j_H_i, wh_i):
        return 0.0
    quad = geo.project(np.asarray(j_H_i, np.float64), geo.image_corners(wh_i[1], wh_i[0])).astype(np.float32)
    box = geo.image_corners(wh_j[1], wh_j[0]).astype(np.float32)
    area, _ = cv2.intersectConvexConvex(quad, box)
    quad_area = abs(cv2.contourArea(quad))
    return float(max(area, 0.0) / max(1.0, min(quad_area, float(wh_j[0] * wh_j[1]))))


def _match(a: Features, b: Features):
    if a.desc is None or b.desc is None or len(a.pts) < F.MIN_MATCHES or len(b.pts) < 2:
        return None
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.desc, b.desc, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < F.RATIO * m[1].distance]
    if len(good) < F.MIN_MATCHES:
        return None
    return a.pts[[m.queryIdx for m in good]], b.pts[[m.trainIdx for m in good]]


def find_overlaps(feats: list[Features], *, min_inliers: int = MIN_INLIERS,
                  max_neighbours: int = MAX_NEIGHBOURS) -> list[Candidate]:
    """Match every two images; the pairs that overlap (``i < j``), each among the
    ``max_neighbours`` best of one of its images."""
    found = []
    for i in range(len(feats)):
        for j in range(i + 1, len(feats)):
            a, b = feats[i], feats[j]
            m = _match(a, b)
            n_matches = 0 if m is None else len(m[0])
            H_small, n_in = F.fit_homography(m, a.small_wh)
            share = 0.0
            if H_small is not None:
                H = geo.resize_H(H_small, a.small_wh, a.full_wh, b.small_wh, b.full_wh)
                share = overlap_share(H, a.full_wh, b.full_wh)
            if H_small is None or n_in < min_inliers or n_in < MIN_INLIER_RATIO * n_matches or share < MIN_OVERLAP:
                continue
            src, tgt = m
            inlier = np.linalg.norm(geo.project(H_small, src.astype(np.float64)) - tgt, axis=1) <= F.RANSAC_REPROJ_PX
            points = geo.project(geo.frame_scale(a.small_wh, a.full_wh), src[inlier].astype(np.float64))
            found.append(Candidate(i, j, H, n_matches, int(n_in), share, points))
    best = {}
    for k in range(len(feats)):
        mine = sorted((c for c in found if k in (c.i, c.j)), key=lambda c: -c.inliers)
        best[k] = {id(c) for c in mine[:max_neighbours]}
    return [c for c in found if id(c) in best[c.i] or id(c) in best[c.j]]
