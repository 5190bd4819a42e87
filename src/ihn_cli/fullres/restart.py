"""Restarts of the full-resolution refinement for doubtful answers, and the choice among the
candidates (what ``--refine fullres`` runs).

:func:`refine_or_restart` keeps :func:`ihn_cli.fullres.coarse_to_fine.refine_fullres`'s answer
from the given start when most of its cells are inliers. Otherwise every start is a candidate
(:data:`STARTS`: the given one with a wider search, SIFT + RANSAC, denser SIFT + MAGSAC++, and each
feature start after one network pass), refined where the stage keeps it, unrefined otherwise; one
photometric score common to all (:func:`ihn_cli.fullres.scoring.agreement`, on one fixed set of
target cells) chooses among them (:func:`choose`).

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry as geo
from ..photometric import gray_float
from ..refine import feature_init
from .cells import scaled, wh
from .coarse_to_fine import MAX_SIDE, FullresResult, refine_fullres
from .scoring import agreement_scorer

__all__ = ["refine_or_restart", "dense_feature_start", "choose", "Candidate", "STARTS", "SURE_INLIER_FRACTION",
           "UNREFINED_MARGIN"]

#: refine_or_restart: the first answer stands when it keeps at least this share of its cells as
#: inliers; otherwise the retries search START/SHIFT px of the 128 frame, and the denser feature
#: start uses this ratio test.
SURE_INLIER_FRACTION = 0.5
RETRY_START_ERROR_MODEL_PX = 8.0
RETRY_MAX_SHIFT_MODEL_PX = 32.0
RETRY_RATIO = 0.85
#: The denser feature start enlarges a small image by at most this factor.
DENSE_MAX_ENLARGE = 2.0
#: The starts tried after a doubtful first answer, in order (the given one again with the wider
#: search, then the feature starts); with a network, each feature start after one network pass
#: too (``NAME+network``).
STARTS = ("given-wide", "features", "features-dense")
#: A start the refinement did not keep wins only when its agreement (a mean NCC) is at least this
#: much above the best trusted candidate's: the best refined one, or the given start when none was
#: refined. An unrefined start is not trustworthy by itself: between estimates that are all about
#: right the agreement differs by a few hundredths where the image has few textured cells (a
#: 128 x 128 pair), and a start far off agrees by tenths less than one near the answer.
UNREFINED_MARGIN = 0.1


@dataclass
class Candidate:
    """One answer :func:`refine_or_restart` may return: ``result`` (its ``tgt_H_src`` the refined
    estimate, or the start where ``result.refined`` is False), from the start ``name``, and its
    agreement (:func:`ihn_cli.fullres.scoring.agreement`)."""

    name: str
    result: FullresResult
    agreement: float


def choose(candidates: list[Candidate]) -> tuple[Candidate, str]:
    """The answer among ``candidates`` (the first is the given start's) and why: the *trusted* one,
    the refined candidate with the highest agreement, or the given start when none was refined;
    instead, the unrefined candidate with the highest agreement where that is at least
    :data:`UNREFINED_MARGIN` above the trusted one's. Ties go to the earlier candidate."""
    refined = [c for c in candidates if c.result.refined]
    trusted = max(refined or candidates[:1], key=lambda c: c.agreement)  # max: the first of equals
    others = [c for c in candidates if not c.result.refined and c is not trusted]
    best_other = max(others, key=lambda c: c.agreement, default=None)
    if best_other is None or best_other.agreement < trusted.agreement + UNREFINED_MARGIN:
        return trusted, ("the best refined candidate" if trusted.result.refined
                         else "no other candidate clearly better")
    if not np.isfinite(trusted.agreement):
        return best_other, "unrefined; the given start is not a proper homography"
    than = f"the best refined candidate, {trusted.name}" if trusted.result.refined else "the given start"
    return best_other, f"unrefined, {best_other.agreement - trusted.agreement:.4f} above {than}"


def refine_or_restart(src_img, tgt_img, tgt_H_src, *, network=None, **kw) -> FullresResult:
    """:func:`refine_fullres` from ``tgt_H_src``, and from other starts when that answer is doubtful.

    The answer from ``tgt_H_src`` stands when the stage keeps it with most of its cells inliers
    (:data:`SURE_INLIER_FRACTION`). Otherwise the stage runs again from each of :data:`STARTS` with
    a wider search (:data:`RETRY_START_ERROR_MODEL_PX`) and divergence limit
    (:data:`RETRY_MAX_SHIFT_MODEL_PX`): the given start, SIFT + RANSAC
    (:func:`ihn_cli.refine.feature_init`), denser SIFT + MAGSAC++ (:func:`dense_feature_start`),
    and, with ``network``, each feature start after one network pass. Every start that is a proper
    homography is a candidate, refined where the stage kept it; all are scored by one agreement on
    one fixed set of target cells, and :func:`choose` picks the answer. Its ``start`` says which
    (``given``, ``given-wide``, ``features``, ``features-dense``, ``features+network``,
    ``features-dense+network``), its ``detail`` why; ``refined`` is False where the answer is a
    start the stage did not keep.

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
    src_wh, tgt_wh = wh(np.asarray(src_img)), wh(np.asarray(tgt_img))
    wide = {"max_shift_px": RETRY_MAX_SHIFT_MODEL_PX * max(tgt_wh) / 128.0,
            "start_error_px": RETRY_START_ERROR_MODEL_PX, **kw}
    make = {"given-wide": lambda: tgt_H_src, "features": lambda: feature_init(src_img, tgt_img).tgt_H_src,
            "features-dense": lambda: dense_feature_start(src_img, tgt_img)}
    starts = [(name, make[name]()) for name in STARTS]
    if network is not None:
        starts += [(f"{name}+network", network(H)) for name, H in starts if H is not None and name != "given-wide"]
    results = [("given", first)]
    tried = []
    for name, H in starts:
        if H is None:
            tried.append(f"{name}: no estimate")
            continue
        r = refine_fullres(src_img, tgt_img, H, **wide)
        results.append((name, r))
        if not r.refined:
            tried.append(f"{name}: {r.detail}")
    src_g, _ = gray_float(src_img, kw.get("max_side", MAX_SIDE))
    tgt_g, _ = gray_float(tgt_img, kw.get("max_side", MAX_SIDE))
    score = agreement_scorer(src_g, tgt_g)
    agreement = lambda H: score(geo.resize_H(H, src_wh, wh(src_g), tgt_wh, wh(tgt_g)))  # noqa: E731
    # The given start is always the first candidate (-inf where it is not a proper homography);
    # another start the stage did not keep is one only where it is proper, and once.
    given = Candidate("given", first, agreement(first.tgt_H_src) if geo.is_proper(first.tgt_H_src, src_wh)
                      else -np.inf)
    candidates = [given] + [Candidate(name, r, agreement(r.tgt_H_src)) for name, r in results[1:]
                            if r.refined or (name != "given-wide" and geo.is_proper(r.tgt_H_src, src_wh))]
    best, why = choose(candidates)
    r = best.result
    r.start, r.elapsed_ms = best.name, first.elapsed_ms + (time.perf_counter() - t0) * 1000.0
    listed = ", ".join(f"{c.name} {c.agreement:.4f}" + ("" if c.result.refined else " unrefined")
                       for c in candidates if c is not best and np.isfinite(c.agreement))
    if best is given and not any(c.result.refined for c in candidates):  # nothing clearly better than it
        r.detail += "; from the other starts too: " + "; ".join(tried)
        if listed:
            r.detail += f" (agreement: given {best.agreement:.4f}; {listed})"
        return r
    r.detail = (f"from the {best.name} start (agreement {best.agreement:.4f}; {why}"
                + (f"; {listed}" if listed else "") + f"): {r.detail}")
    return r


def dense_feature_start(src_img, tgt_img, max_side: int = 1024) -> np.ndarray | None:
    """A start for hard pairs: ``sift-dense`` features (:mod:`ihn_cli.features`), the looser ratio
    :data:`RETRY_RATIO`, MAGSAC++, on 8-bit gray copies scaled to a long side of ``max_side``, small
    images enlarged by at most :data:`DENSE_MAX_ENLARGE` (SIFT finds few keypoints on them).
    ``tgt_H_src`` in the images' own pixels, or None."""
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
