"""Anchoring a sequence's frames: each frame refined directly against the reference frame, or the
latest key frame, from the chain's prediction (see :mod:`ihn_cli.sequence`)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as geo
from .errors import InputError
from .frames import Frame

__all__ = ["ANCHOR_REFINES", "MIN_ANCHOR_OVERLAP", "KEYFRAME_OVERLAP", "ANCHOR_MAX_SHIFT_MODEL_PX",
           "ANCHOR_NCC_TOLERANCE", "overlap", "Anchors"]

#: The refinements that can anchor a frame (the links' ``refine``; ``none`` chains every frame).
ANCHOR_REFINES = ("fullres", "ecc")
#: A frame is refined against an anchor frame when it covers at least this share of the anchor's area.
MIN_ANCHOR_OVERLAP = 0.5
#: A placed frame covering less than this share of the latest key frame (or the reference) becomes the key frame.
KEYFRAME_OVERLAP = 0.8
#: The anchoring refinement may move a corner at most this far from the chain's prediction, px of a
#: 128 px frame (scaled to the anchor's long side): the prediction is off by about one link's error.
ANCHOR_MAX_SHIFT_MODEL_PX = 2.0
#: The anchoring refinement is kept unless it lowers the agreement by more than this: from a start
#: a fraction of a pixel off, the agreement is no guide (under noise and JPEG blocks it can be
#: higher 0.2 px off than at the truth: interpolating between pixels smooths them), while a wrong
#: optimum costs far more.
ANCHOR_NCC_TOLERANCE = 2e-3


def overlap(a_H_k, k_wh, a_wh) -> float:
    """The share of the ``a_wh = (w, h)`` anchor frame's area that the ``k_wh`` frame covers when
    placed by ``a_H_k`` (frame k's pixel -> the anchor's pixel); 0.0 for an improper homography."""
    if not geo.is_proper(a_H_k, k_wh):
        return 0.0
    quad = geo.project(np.asarray(a_H_k, np.float64), geo.image_corners(k_wh[1], k_wh[0])).astype(np.float32)
    box = geo.image_corners(a_wh[1], a_wh[0]).astype(np.float32)
    area, _ = cv2.intersectConvexConvex(quad, box)
    return float(max(area, 0.0) / ((a_wh[0] - 1) * (a_wh[1] - 1)))


@dataclass
class _Anchor:
    index: int
    gray: np.ndarray  # (h, w) float32 in [0, 1], full size
    ref_H: np.ndarray  # this anchor's pixel -> the reference's pixel

    @property
    def wh(self) -> tuple[int, int]:
        return int(self.gray.shape[1]), int(self.gray.shape[0])


class Anchors:
    """The reference frame and the latest key frame; places frames against them (see the module's docstring).

    Args:
        reference: the reference frame.
        keyframes: whether key frames are made (else only the reference is an anchor).
        refine: the anchoring refinement, one of :data:`ANCHOR_REFINES`.
    """

    def __init__(self, reference: Frame, keyframes: bool = True, refine: str = "fullres"):
        from .photometric import gray_float

        if refine not in ANCHOR_REFINES:
            raise InputError(f"cannot anchor with refine {refine!r}", hint="use " + ", ".join(ANCHOR_REFINES))
        self._gray = lambda img: gray_float(img)[0]  # noqa: E731
        self.reference = _Anchor(reference.index, self._gray(reference.image), np.eye(3))
        self.key: _Anchor | None = None
        self.keyframes = keyframes
        self.refine = refine

    def _refine(self, gray, anchor: _Anchor, a_H_k, src_mask):
        """The anchoring refinement of ``a_H_k`` (frame -> anchor pixels): a RefineResult."""
        max_shift_px = ANCHOR_MAX_SHIFT_MODEL_PX * max(anchor.wh) / 128.0
        if self.refine == "fullres":
            from .fullres import refine_fullres

            return refine_fullres(gray, anchor.gray, a_H_k, max_shift_px=max_shift_px,
                                  ncc_tolerance=ANCHOR_NCC_TOLERANCE)
        from .refine import MAX_SIDE, refine_ecc

        # The prediction is about a link's error off: one level at the working size (coarser
        # levels would only lose precision).
        return refine_ecc(gray, anchor.gray, a_H_k, src_mask=src_mask, min_level_side=MAX_SIDE,
                          max_shift_px=max_shift_px, ncc_tolerance=ANCHOR_NCC_TOLERANCE)

    def place(self, frame: Frame, ref_H_pred, src_mask=None) -> tuple[np.ndarray, dict]:
        """``(ref_H_k, info)`` for ``frame`` from the chain's prediction ``ref_H_pred`` (``(3, 3)``).

        ``info`` is ``{"anchor": "reference" | "keyframe" | "chain", "anchor_frame": index or None,
        "anchor_status": ...}``: ``ok`` when refined against an anchor, else why not (``overlap``:
        no anchor overlaps enough; or the refinement's ``failed``, ``diverged``, ``worse``).
        """
        gray = self._gray(frame.image)
        k_wh = (int(gray.shape[1]), int(gray.shape[0]))
        ref_H_pred = geo.normalize(np.asarray(ref_H_pred, np.float64))
        status = "overlap"
        ref_H, info = ref_H_pred, None
        for a in [self.reference] + ([self.key] if self.key is not None else []):
            a_H_k = geo.compose(geo.invert(a.ref_H), ref_H_pred)
            if overlap(a_H_k, k_wh, a.wh) < MIN_ANCHOR_OVERLAP:
                continue
            r = self._refine(gray, a, a_H_k, src_mask)
            if r.refined:
                ref_H = geo.compose(a.ref_H, r.tgt_H_src)
                info = {"anchor": "reference" if a is self.reference else "keyframe", "anchor_frame": a.index,
                        "anchor_status": "ok"}
                break
            status = r.status
        if info is None:
            info = {"anchor": "chain", "anchor_frame": None, "anchor_status": status}
        if self.keyframes:
            latest = self.key if self.key is not None else self.reference
            cover = overlap(geo.compose(geo.invert(latest.ref_H), ref_H), k_wh, latest.wh)
            # An anchored frame takes over before the key frame goes out of reach; a chained one
            # only once nothing is left to anchor to.
            if cover < (KEYFRAME_OVERLAP if info["anchor"] != "chain" else MIN_ANCHOR_OVERLAP):
                self.key = _Anchor(frame.index, gray, ref_H)
        return ref_H, info
