"""A planar mosaic from images in any order: overlap graph, pairs aligned, one adjustment, pixels.

:func:`plan` finds the overlapping pairs (:mod:`.overlap`, SIFT on copies of
:data:`~.overlap.GRAPH_SIDE` px), aligns each with the full pipeline on the part of each image
that the other shows (:func:`overlap_box`, cut from copies of at most ``work_side`` px;
``Aligner.align(a, b, init="features")``: the feature estimate pre-warps the source, so that the
network sees the moderate motion it was trained on, and the full-resolution refinement finishes),
keeps the largest connected group of images and adjusts every homography to the reference image
over the pairs' keypoints (:mod:`.adjust`, which drops a pair the others contradict).
:func:`render` then warps the images at full size and blends them (:mod:`.composite`).

Images are paths (read when needed, never all at full size at once) or arrays.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from .. import geometry as geo
from ..errors import IHNError, InputError
from . import adjust as adj
from . import composite as comp
from . import overlap as ov

__all__ = ["MIN_CONFIDENCE", "MIN_CROP", "OVERLAP_MARGIN", "WORK_SIDE", "ImageRecord", "Mosaic", "overlap_box",
           "plan", "render"]

#: The long side of the copies the pairs are aligned on, px (the images' own size when smaller).
WORK_SIDE = 2048
#: A pair whose alignment scores below this confidence is not used.
MIN_CONFIDENCE = 0.2
#: A pair is aligned on the bounding boxes of its overlap in its two images, grown by this share
#: of each image's sides: none, so that the two boxes show about the same scene (a margin that one
#: image's edge cuts and the other's does not shifts one box against the other) ...
OVERLAP_MARGIN = 0.0
#: ... and at least this many px a side.
MIN_CROP = 96


@dataclass
class ImageRecord:
    """One input image: ``path`` (None for an array), ``wh`` (w, h), ``status`` (``stitched`` or
    ``dropped``), ``reason`` (why dropped), ``mosaic_H`` (3, 3) its pixels -> the mosaic's (None when
    dropped), ``confidence``: the mean confidence of the pairs that placed it."""

    path: str | None
    wh: tuple[int, int]
    status: str = "dropped"
    reason: str | None = None
    mosaic_H: np.ndarray | None = None
    confidence: float | None = None

    def to_dict(self) -> dict:
        return {"path": self.path, "size": list(self.wh), "status": self.status, "reason": self.reason,
                "mosaic_H_image": None if self.mosaic_H is None else self.mosaic_H.tolist(),
                "confidence": self.confidence}


@dataclass
class Mosaic:
    """What :func:`plan` found: the images, the mosaic's ``size`` (W, H), the ``reference`` image's
    index, the pairs used and dropped (JSON-able dicts) and how many pairs were tested."""

    images: list[ImageRecord]
    size: tuple[int, int]
    reference: int
    pairs: list[dict]
    dropped_pairs: list[dict]
    pairs_tested: int
    elapsed_s: float = 0.0
    sources: list = field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        return {"mosaic_size": list(self.size), "reference": self.reference,
                "images": [r.to_dict() for r in self.images], "pairs": self.pairs,
                "dropped_pairs": self.dropped_pairs, "pairs_tested": self.pairs_tested,
                "elapsed_s": round(self.elapsed_s, 3)}


def _read(source, max_side: int | None):
    """``(image, full (w, h))``: a path read at most ``max_side`` px long, or an array shrunk so."""
    from ..imageio import image_size, read_image_reduced, reduce_image, to_uint8_rgb

    if isinstance(source, np.ndarray):
        img = source if max_side is None else reduce_image(source, max_side)
        return to_uint8_rgb(img), image_size(source)
    if max_side is None:
        from ..imageio import read_image

        img = read_image(source)
        return to_uint8_rgb(img), image_size(img)
    img, full = read_image_reduced(source, max_side)
    return to_uint8_rgb(img), tuple(full)


def overlap_box(j_H_i, wh_i, wh_j, margin: float = OVERLAP_MARGIN) -> tuple[int, int, int, int]:
    """The part of image i that image j shows under ``j_H_i``: the bounding box of the two images'
    intersection in image i's pixels, grown by ``margin`` of image i's sides (at least
    :data:`MIN_CROP` px a side where the image has them), ``(x0, y0, x1, y1)``, ``x1``/``y1`` exclusive;
    the whole image where the intersection is empty."""
    w, h = wh_i
    quad = geo.project(geo.invert(np.asarray(j_H_i, np.float64)), geo.image_corners(wh_j[1], wh_j[0]))
    box = geo.image_corners(h, w)
    area, poly = cv2.intersectConvexConvex(quad.astype(np.float32), box.astype(np.float32))
    if poly is None or area <= 0:
        return 0, 0, w, h
    poly = poly.reshape(-1, 2)
    lo = np.maximum(poly.min(0) - margin * np.array([w, h]), 0)
    hi = np.minimum(poly.max(0) + margin * np.array([w, h]) + 1, [w, h])
    for d, side in ((0, w), (1, h)):  # at least MIN_CROP px (the whole side where it is shorter)
        need = min(MIN_CROP, side)
        if hi[d] - lo[d] < need:
            mid = min(max((lo[d] + hi[d]) / 2, need / 2), side - need / 2)
            lo[d], hi[d] = mid - need / 2, mid + need / 2
    x0, y0 = (max(0, int(np.floor(v))) for v in lo)
    x1, y1 = min(w, int(np.ceil(hi[0]))), min(h, int(np.ceil(hi[1])))
    return x0, y0, x1, y1


def _align_pair(aligner, sources, c: ov.Candidate, whs, work_side: int, cache: dict):
    """The pipeline's ``j_H_i`` (images' own pixels) and its result, for candidate ``c``.

    The pair is aligned on the parts of its working copies that the other image shows
    (:func:`overlap_box` of the overlap search's estimate): the network and the refinement then
    see the shared scene, not mostly the rest of each image, and do less work."""
    def get(k):
        if k not in cache:
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            cache[k] = _read(sources[k], work_side)[0]
        return cache[k]

    a, b = get(c.i), get(c.j)
    wh_a, wh_b = (a.shape[1], a.shape[0]), (b.shape[1], b.shape[0])
    H0 = geo.resize_H(c.j_H_i, whs[c.i], wh_a, whs[c.j], wh_b)  # the search's estimate, working pixels
    ax0, ay0, ax1, ay1 = overlap_box(H0, wh_a, wh_b)
    bx0, by0, bx1, by1 = overlap_box(geo.invert(H0), wh_b, wh_a)
    res = aligner.align(a[ay0:ay1, ax0:ax1], b[by0:by1, bx0:bx1], init="features")
    # crop pixel = working pixel - the crop's corner, on both sides
    T_a = np.array([[1, 0, -ax0], [0, 1, -ay0], [0, 0, 1]], np.float64)
    T_b_inv = np.array([[1, 0, bx0], [0, 1, by0], [0, 0, 1]], np.float64)
    H = geo.compose(T_b_inv, geo.compose(res.tgt_H_src, T_a))
    return geo.resize_H(H, wh_a, whs[c.i], wh_b, whs[c.j]), res


def _components(n: int, edges: list[adj.Edge]) -> list[set]:
    groups = [{k} for k in range(n)]
    for e in edges:
        gi = next(g for g in groups if e.i in g)
        gj = next(g for g in groups if e.j in g)
        if gi is not gj:
            gi |= gj
            groups.remove(gj)
    return groups


def plan(aligner, sources: list, *, reference: int | None = None, graph_side: int = ov.GRAPH_SIDE,
         work_side: int = WORK_SIDE, min_confidence: float = MIN_CONFIDENCE,
         max_disagreement_px: float = adj.MAX_DISAGREEMENT_PX,
         progress: Callable[[str], None] | None = None) -> Mosaic:
    """Place the images (paths or arrays) in one mosaic frame; see the module's docstring.

    Args:
        reference: the index of the image whose pixels the mosaic keeps (up to a translation);
            None = the best connected image.
    Raises:
        InputError: fewer than two images, an unreadable one, or no two images that overlap.
    """
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    if len(sources) < 2:
        raise InputError(f"a mosaic needs at least two images, got {len(sources)}")
    if reference is not None and not 0 <= reference < len(sources):
        raise InputError(f"reference {reference} outside 0..{len(sources) - 1}")
    feats = []
    for k, s in enumerate(sources):
        say(f"features {k + 1}/{len(sources)}")
        small, full = _read(s, graph_side)
        feats.append(ov.describe(small, full))
    whs = {k: f.full_wh for k, f in enumerate(feats)}
    records = [ImageRecord(s if not isinstance(s, np.ndarray) else None, whs[k]) for k, s in enumerate(sources)]
    candidates = ov.find_overlaps(feats)
    edges, dropped, cache = [], [], {}
    for n, c in enumerate(candidates):
        say(f"aligning pair {n + 1}/{len(candidates)}")
        try:
            H, res = _align_pair(aligner, sources, c, whs, work_side, cache)
        except IHNError as e:
            dropped.append({"images": [c.i, c.j], "reason": f"alignment failed: {e}"})
            continue
        score = float(res.confidence.score) if res.confidence is not None else 1.0
        if score < min_confidence:
            dropped.append({"images": [c.i, c.j], "reason": f"confidence {score:.2f} below {min_confidence:g}",
                            "confidence": score})
            continue
        p, q = adj.pair_points(H, c.points, whs[c.i], whs[c.j])
        if len(p) < 8:
            dropped.append({"images": [c.i, c.j], "reason": "the aligned images barely overlap", "confidence": score})
            continue
        e = adj.Edge(c.i, c.j, H, score, p, q)
        e.info = {"feature_inliers": c.inliers, "refine_status": res.refine_status}
        edges.append(e)
    cache.clear()
    groups = _components(len(sources), edges)
    weight = {k: sum(e.weight for e in edges if k in (e.i, e.j)) for k in range(len(sources))}
    if reference is not None:
        group = next(g for g in groups if reference in g)
    else:
        group = max(groups, key=lambda g: (len(g), sum(weight[k] for k in g)))
    if len(group) < 2:
        raise InputError("no two of the images overlap" if reference is None else
                         f"the reference image {reference} overlaps none of the others")
    ref = reference if reference is not None else max(group, key=lambda k: weight[k])
    say("global adjustment")
    ref_H, kept, bad = adj.adjust([e for e in edges if e.i in group], ref, max_disagreement_px)
    mosaic_H, size = comp.mosaic_frame(ref_H, {k: whs[k] for k in ref_H})
    for k, r in enumerate(records):
        if k in mosaic_H:
            r.status, r.mosaic_H = "stitched", mosaic_H[k]
            mine = [e.weight for e, _ in kept if k in (e.i, e.j)]
            r.confidence = float(np.mean(mine)) if mine else None
        else:
            touched = any(k in (c.i, c.j) for c in candidates)
            r.reason = ("not connected to the mosaic's images" if touched
                        else "overlaps none of the other images")
    pairs = [{"images": [e.i, e.j], "confidence": e.weight, "disagreement_px": round(px, 4), **e.info}
             for e, px in kept]
    dropped += [{"images": [e.i, e.j], "reason": "contradicts the other pairs (cycle consistency)",
                 "confidence": e.weight, "disagreement_px": round(px, 4)} for e, px in bad]
    return Mosaic(records, size, ref, pairs, dropped, len(sources) * (len(sources) - 1) // 2,
                  time.perf_counter() - t0, list(sources))


def render(mosaic: Mosaic, *, blend: str = "multiband", compensate: bool = True,
           progress: Callable[[str], None] | None = None) -> np.ndarray:
    """The mosaic's pixels ``(H, W, 3)`` uint8 RGB, from the images at full size (:mod:`.composite`)."""
    placed = {k: r.mosaic_H for k, r in enumerate(mosaic.images) if r.mosaic_H is not None}
    whs = {k: mosaic.images[k].wh for k in placed}

    def read(k, scale):
        if scale >= 1.0:
            return _read(mosaic.sources[k], None)[0]
        w, h = whs[k]
        return _read(mosaic.sources[k], max(1, round(max(w, h) * scale)))[0]

    return comp.composite(read, placed, whs, mosaic.size, blend=blend, compensate=compensate, progress=progress)
