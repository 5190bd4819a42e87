"""Retries of the full-resolution refinement for doubtful answers (what ``--refine fullres`` runs).

:func:`refine_or_restart` keeps :func:`ihn_cli.fullres.coarse_to_fine.refine_fullres`'s answer from the given
start when most of its cells are inliers. Otherwise it runs the stage again from several starts
(the given one with a wider search, SIFT + RANSAC, denser SIFT + MAGSAC++, and each feature start
after one network pass) and keeps the best by one photometric score
(:func:`ihn_cli.fullres.scoring.agreement`) common to all of them.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from .. import geometry as geo
from ..photometric import gray_float
from ..refine import feature_init
from .cells import scaled, wh
from .coarse_to_fine import MAX_SIDE, FullresResult, refine_fullres
from .scoring import agreement

__all__ = ["refine_or_restart", "dense_feature_start", "SURE_INLIER_FRACTION"]

#: refine_or_restart: the first answer stands when it keeps at least this share of its cells as
#: inliers; otherwise the retries search START/SHIFT px of the 128 frame, and the denser feature
#: start uses this ratio test.
SURE_INLIER_FRACTION = 0.5
RETRY_START_ERROR_MODEL_PX = 8.0
RETRY_MAX_SHIFT_MODEL_PX = 32.0
RETRY_RATIO = 0.85
#: The denser feature start enlarges a small image by at most this factor.
DENSE_MAX_ENLARGE = 2.0


def refine_or_restart(src_img, tgt_img, tgt_H_src, *, network=None, **kw) -> FullresResult:
    """:func:`refine_fullres` from ``tgt_H_src``, and from other starts when that answer is doubtful.

    The answer from ``tgt_H_src`` stands when the stage keeps it with most of its cells inliers
    (:data:`SURE_INLIER_FRACTION`). Otherwise the stage runs again from several starts with a wider
    search (:data:`RETRY_START_ERROR_MODEL_PX`) and divergence limit
    (:data:`RETRY_MAX_SHIFT_MODEL_PX`): the given start, SIFT + RANSAC
    (:func:`ihn_cli.refine.feature_init`), denser SIFT + MAGSAC++ (:func:`dense_feature_start`),
    and, with ``network``, each of these feature starts after one network pass. Every answer the
    stage keeps is scored by :func:`agreement` on one fixed set of target cells, and the best is
    returned (``start`` says which: ``given``, ``given-wide``, ``features``, ``features-dense``,
    ``features+network``, ``features-dense+network``); when none is kept, the first result, with
    the given start.

    Args:
        network: None, or ``f(tgt_H_src) -> tgt_H_src or None``: the network's answer on the source
            pre-warped by an estimate, composed with it (images' own pixels).
        kw: as :func:`refine_fullres` (a ``max_shift_px`` or ``start_error_px`` given is used for
            every run).
    """
    first = refine_fullres(src_img, tgt_img, tgt_H_src, **kw)
    if first.refined and first.inlier_fraction >= SURE_INLIER_FRACTION:
        return first
    t0 = time.perf_counter()
    src_g, _ = gray_float(src_img, kw.get("max_side", MAX_SIDE))
    tgt_g, _ = gray_float(tgt_img, kw.get("max_side", MAX_SIDE))
    long_side = max(wh(np.asarray(tgt_img)))
    wide = {"max_shift_px": RETRY_MAX_SHIFT_MODEL_PX * long_side / 128.0,
            "start_error_px": RETRY_START_ERROR_MODEL_PX, **kw}
    starts = [("given-wide", tgt_H_src), ("features", feature_init(src_img, tgt_img).tgt_H_src),
              ("features-dense", dense_feature_start(src_img, tgt_img))]
    if network is not None:
        starts += [(f"{name}+network", network(H)) for name, H in starts[1:] if H is not None]
    kept = [("given", first)] if first.refined else []
    tried = []
    for name, H in starts:
        if H is None:
            tried.append(f"{name}: no estimate")
            continue
        r = refine_fullres(src_img, tgt_img, H, **wide)
        if r.refined:
            kept.append((name, r))
        else:
            tried.append(f"{name}: {r.detail}")
    elapsed = first.elapsed_ms + (time.perf_counter() - t0) * 1000.0
    if not kept:
        first.detail += "; from the other starts too: " + "; ".join(tried)
        first.elapsed_ms = elapsed
        return first
    scores = [agreement(src_g, tgt_g, geo.resize_H(r.tgt_H_src, wh(np.asarray(src_img)), wh(src_g),
                                                   wh(np.asarray(tgt_img)), wh(tgt_g))) for _, r in kept]
    best = int(np.argmax(scores))
    name, r = kept[best]
    r.start, r.elapsed_ms = name, elapsed
    others = ", ".join(f"{n} {sc:.4f}" for (n, _), sc in zip(kept, scores) if n != name)
    r.detail = (f"from the {name} start (agreement {scores[best]:.4f}" + (f"; {others}" if others else "")
                + f"): {r.detail}")
    return r


def dense_feature_start(src_img, tgt_img, max_side: int = 1024) -> np.ndarray | None:
    """A start for hard pairs: ``sift-dense`` features (:mod:`ihn_cli.features`), the looser ratio
    :data:`RETRY_RATIO`, MAGSAC++, on 8-bit gray copies scaled to a long side of ``max_side``, small
    images enlarged by at most :data:`DENSE_MAX_ENLARGE` (SIFT finds few keypoints on them). ``tgt_H_src`` in the images' own pixels, or None."""
    from .. import features as F

    def working(img):
        g, _ = gray_float(img)
        f = min(max_side / max(g.shape), DENSE_MAX_ENLARGE)
        g = cv2.resize(g, scaled(g, f), interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_CUBIC)
        return np.round(np.clip(g, 0, 1) * 255).astype(np.uint8)

    s8, t8 = working(src_img), working(tgt_img)
    W, _ = F.fit_homography(F.match(s8, t8, "sift-dense", RETRY_RATIO), wh(s8), "magsac")
    if W is None:
        return None
    src_wh, tgt_wh = wh(np.asarray(src_img)), wh(np.asarray(tgt_img))
    return geo.resize_H(W, wh(s8), src_wh, wh(t8), tgt_wh)
