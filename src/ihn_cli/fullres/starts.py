"""The starts the candidates of :mod:`ihn_cli.fullres.restart` begin from, besides the given one:
feature estimates (SIFT + RANSAC, denser SIFT + MAGSAC++, affine-covariant SIFT + MAGSAC++) and
the similarities that turn the source by a quarter turn or zoom it, for the network to go on from.

Every start is a ``tgt_H_src`` between the images' own pixels, or None where there is none.
Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import features as F
from .. import geometry as geo
from ..prepared import PreparedPair
from ..refine import feature_init
from .cells import scaled, wh

__all__ = [
    "DENSE_MAX_ENLARGE",
    "RETRY_RATIO",
    "TURNS",
    "ZOOMS",
    "affine_feature_start",
    "dense_feature_start",
    "feature_start",
    "similarity",
    "turn_zoom_starts",
]

#: The denser feature start's ratio test, and how much it enlarges a small image at most.
RETRY_RATIO = 0.85
DENSE_MAX_ENLARGE = 2.0
#: The network's starts over the source turned by these angles (degrees, counter-clockwise as seen
#: in the image) and zoomed by these factors, all their combinations but no turn and no zoom.
TURNS = (0, 90, 180, 270)
ZOOMS = (1.0, 0.5, 2.0)


def _gray8(prepared: PreparedPair, max_side: int, max_enlarge: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(src, tgt)`` 8-bit gray copies scaled to a long side of ``max_side`` (enlarged by at most
    ``max_enlarge``), from the pair's gray copies at their own size; made once per pair and size."""

    def make():
        out = []
        for g in prepared.gray(None):
            f = min(max_side / max(g.shape), max_enlarge)
            if f != 1.0:
                g = cv2.resize(g, scaled(g, f), interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_CUBIC)
            out.append(np.round(np.clip(g, 0, 1) * 255).astype(np.uint8))
        return tuple(out)

    return prepared.made(("starts gray8", max_side, max_enlarge), make)


def _fit(prepared: PreparedPair, kind: str, ratio: float, max_side: int, max_enlarge: float = 1.0):
    s8, t8 = _gray8(prepared, max_side, max_enlarge)
    W, _ = F.fit_homography(F.match(s8, t8, kind, ratio), wh(s8), "magsac")
    if W is None:
        return None
    return geo.resize_H(W, wh(s8), prepared.src_wh, wh(t8), prepared.tgt_wh)


def feature_start(prepared: PreparedPair) -> np.ndarray | None:
    """SIFT + RANSAC (:func:`ihn_cli.refine.feature_init`, on the pair's gray copies), whether or
    not it is confident."""
    return feature_init(*prepared.gray(None)).tgt_H_src


def dense_feature_start(src_img, tgt_img, max_side: int = 1024, prepared: PreparedPair | None = None
                        ) -> np.ndarray | None:
    """A start for hard pairs: ``sift-dense`` features (:mod:`ihn_cli.features`), the looser ratio
    :data:`RETRY_RATIO`, MAGSAC++, on 8-bit gray copies scaled to a long side of ``max_side``, small
    images enlarged by at most :data:`DENSE_MAX_ENLARGE` (SIFT finds few keypoints on them)."""
    return _fit(PreparedPair.of(src_img, tgt_img, prepared), "sift-dense", RETRY_RATIO, max_side, DENSE_MAX_ENLARGE)


def affine_feature_start(prepared: PreparedPair) -> np.ndarray | None:
    """The late start for strong tilt: affine-covariant SIFT (``asift``, OpenCV's ``AffineFeature``;
    :mod:`ihn_cli.features`) + MAGSAC++ on copies of at most ``features.ASIFT_MAX_SIDE`` px, as the
    ``asift`` baseline; None where it finds no model."""
    return _fit(prepared, "asift", F.RATIO, F.ASIFT_MAX_SIDE)


def similarity(src_wh, tgt_wh, turn_deg: float, zoom: float) -> np.ndarray:
    """The ``tgt_H_src`` that puts the source's centre on the target's, turned by ``turn_deg``
    (counter-clockwise on screen) and scaled by ``zoom`` times the ratio of the images' sizes
    (the geometric mean of the two sides' ratios, so that a turn keeps the source's shape)."""
    (sw, sh), (tw, th) = src_wh, tgt_wh
    k = zoom * np.sqrt((tw * th) / (sw * sh))
    a = np.deg2rad(turn_deg)
    c, s = k * np.cos(a), k * np.sin(a)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # y points down: +a turns counter-clockwise
    to_src_centre = np.array([[1.0, 0.0, -(sw - 1) / 2], [0.0, 1.0, -(sh - 1) / 2], [0.0, 0.0, 1.0]])
    from_tgt_centre = np.array([[1.0, 0.0, (tw - 1) / 2], [0.0, 1.0, (th - 1) / 2], [0.0, 0.0, 1.0]])
    return from_tgt_centre @ R @ to_src_centre


def turn_zoom_starts(src_wh, tgt_wh) -> list[tuple[str, np.ndarray]]:
    """``(name, tgt_H_src)`` for every turn of :data:`TURNS` and zoom of :data:`ZOOMS` but neither
    (the network's own start): ``turn90``, ``zoom0.5``, ``turn180-zoom2``, ..."""
    out = []
    for turn in TURNS:
        for zoom in ZOOMS:
            if turn == 0 and zoom == 1.0:
                continue
            name = "-".join(([f"turn{turn}"] if turn else []) + ([f"zoom{zoom:g}"] if zoom != 1.0 else []))
            out.append((name, similarity(src_wh, tgt_wh, turn, zoom)))
    return out
