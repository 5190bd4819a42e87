"""Around the network: a feature-based start for large motion, and ECC refinement at full resolution.

IHN sees both images at 128 x 128, so its answer is only as precise as that frame (an error of
1 px there is 8 px on a 1024 px photo), and it was trained on corner motions of at most
+-32 px of 128 (a quarter of the image). This module adds the two classical steps that fix
each limit:

* :func:`feature_init` (before the network): SIFT (or ORB) + RANSAC on the images themselves.
  For motion beyond the training range the source is pre-warped with this estimate, the network
  aligns the pre-warped pair, and the two are composed (see :mod:`ihn_cli.api`).
* :func:`refine_ecc` (after the network): OpenCV's ``findTransformECC`` with
  ``MOTION_HOMOGRAPHY``, started from the network's estimate, on grayscale float32 copies of
  the images at their own resolution (capped, see below), coarse to fine. A guard keeps the
  coarse estimate when ECC fails, diverges, or lowers the photometric agreement.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel it shows; pixel centres at integer coordinates; sizes ``(w, h)``.

ECC's direction
---------------
``findTransformECC(template, input, W)`` finds the warp ``W`` that maps a *template* pixel to
the *input* pixel it corresponds to (``input(W x) ~ template(x)``). With the **source as the
template and the target as the input**, ``W`` is exactly ``tgt_H_src``, so the network's estimate
goes in as the start and the answer comes out as the result, with no inversion. (Target pixels
outside the overlap are ignored by OpenCV: it warps a validity mask of the input along.)

Working size and pyramid
------------------------
Each image is shrunk (area averaging) so that its long side is at most ``max_side``
(:data:`MAX_SIDE` = 1024 px); the answer is converted back to the images' own pixels with
:func:`ihn_cli.geometry.resize_H`. ECC then runs coarse to fine on a pyramid of halvings of the
working size, as long as the coarsest long side stays >= ``min_level_side``
(:data:`MIN_LEVEL_SIDE` = 160 px): 1024 -> 512 -> 256 for a 1024 px photo, one level for 128 px.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

from . import features as F
from . import geometry as geo
from .photometric import gray_float, ncc
from .prepared import PreparedPair, begin

__all__ = [
    "MAX_SIDE",
    "MIN_LEVEL_SIDE",
    "ECC_ITERS",
    "ECC_EPS",
    "GAUSS_FILT_SIZE",
    "MAX_SHIFT_MODEL_PX",
    "FEATURE_MIN_INLIERS",
    "AUTO_MOTION_PX",
    "RefineResult",
    "FeatureEstimate",
    "gray_float",
    "pyramid_factors",
    "refine_ecc",
    "feature_init",
    "model_frame_motion",
    "choose_init",
    "prewarp",
]

log = logging.getLogger("ihn_cli")

#: Largest long side, px, at which ECC (and the feature detector) works; bigger images are shrunk.
MAX_SIDE = 1024
#: The coarsest pyramid level keeps a long side of at least this many px.
MIN_LEVEL_SIDE = 160
#: ECC's termination: at most this many iterations per level, or a correlation gain below ECC_EPS.
ECC_ITERS = 50
ECC_EPS = 1e-6
#: ECC's Gaussian pre-filter (kernel size, odd; 1 = none). Not OpenCV's default of 5: the blur
#: takes away the fine detail that sets the sub-pixel answer, most on small images (docs/refine.md).
GAUSS_FILT_SIZE = 1
#: Divergence guard: ECC may move the overlap at most this far from the start, in px of the
#: network's 128 px frame (scaled to the target's long side: 64 px on a 1024 px target).
MAX_SHIFT_MODEL_PX = 8.0
#: A feature estimate is trusted with at least this many RANSAC inliers (and 25 % of the matches).
FEATURE_MIN_INLIERS = 12
FEATURE_MIN_INLIER_RATIO = 0.25
#: ``init="auto"`` uses the features when they move a corner by more than this, px of the 128 frame.
AUTO_MOTION_PX = 24.0


# ----------------------------------------------------------------------------------------------
# helpers


def _resized(gray: np.ndarray, factor: float) -> np.ndarray:
    if factor == 1.0:
        return gray
    h, w = gray.shape
    return cv2.resize(gray, (max(1, round(w * factor)), max(1, round(h * factor))), interpolation=cv2.INTER_AREA)


def _wh(a: np.ndarray) -> tuple[int, int]:
    return int(a.shape[1]), int(a.shape[0])


def pyramid_factors(long_side: int, min_level_side: int = MIN_LEVEL_SIDE) -> list[float]:
    """The pyramid's scale factors, coarse to fine, for a working image of ``long_side`` px:
    halvings while the level's long side stays >= ``min_level_side``; always ends with 1.0."""
    factors = [1.0]
    while long_side * factors[0] / 2 >= min_level_side:
        factors.insert(0, factors[0] / 2)
    return factors


# ----------------------------------------------------------------------------------------------
# ECC


@dataclass
class RefineResult:
    """What :func:`refine_ecc` did.

    Attributes:
        tgt_H_src: ``(3, 3)`` float64, the refined estimate, or the start when it was not kept.
        refined: whether the ECC result was kept.
        status: ``"ok"`` (kept); ``"failed"`` (ECC raised, or gave a non-finite or degenerate
            warp); ``"diverged"`` (the overlap moved more than the limit from the start:
            :func:`ihn_cli.geometry.overlap_shift`);
            ``"worse"`` (the photometric agreement went down).
        detail: one line that says why, for logs.
        ncc_before, ncc_after: zero-mean normalised cross-correlation on the overlap at the
            working size (Gaussian pre-filtered as ECC sees it), at the start and at the ECC
            result (None where not computed).
        shift_px: how far the overlap moved from the start, target pixels (None when ECC failed).
        levels: pyramid levels run; elapsed_ms: wall time.
    """

    tgt_H_src: np.ndarray
    refined: bool
    status: str
    detail: str
    ncc_before: float | None = None
    ncc_after: float | None = None
    shift_px: float | None = None
    levels: int = 0
    elapsed_ms: float = 0.0


MIN_MASK_PIXELS = 64  # fewer valid pixels than this and the mask is ignored


def refine_ecc(src_img, tgt_img, tgt_H_src, *, max_side: int = MAX_SIDE, min_level_side: int = MIN_LEVEL_SIDE,
               iters: int = ECC_ITERS, eps: float = ECC_EPS, gauss_filt_size: int = GAUSS_FILT_SIZE,
               max_shift_px: float | None = None, src_mask=None, ncc_tolerance: float = 0.0,
               prepared=None) -> RefineResult:
    """Refine ``tgt_H_src`` with ECC (``MOTION_HOMOGRAPHY``), coarse to fine, with a guard.

    Args:
        src_img, tgt_img: the images at their own size (any layout ``to_rgb_float`` takes, or
            ``(h, w)`` float32 gray in [0, 1]).
        tgt_H_src: ``(3, 3)`` the start (the network's estimate), in the images' own pixels.
        max_side: long-side cap of the working copies; min_level_side: see :func:`pyramid_factors`.
        iters, eps: ECC's termination per level (``TERM_CRITERIA_COUNT | EPS``).
        gauss_filt_size: ECC's Gaussian pre-filter size (odd; 1 = none).
        max_shift_px: the divergence limit in target pixels; None = :data:`MAX_SHIFT_MODEL_PX`
            scaled from 128 to the target's long side.
        src_mask: optional ``(h_s, w_s)`` inlier weights in [0, 1] at the source's size (an -mov
            model's mask): ECC then ignores the pixels under 0.5 (moving objects), seen through
            each level's start warp in the target's frame.
        ncc_tolerance: the guard keeps the start only when the agreement goes down by more than
            this (0 = any drop; a start already within a fraction of a pixel has the same ncc as
            ECC's answer to 4 digits, and rounding then decides).
        prepared: the :class:`ihn_cli.prepared.PreparedPair` of these images, whose working
            copies and levels other runs share (None: made here).
    Returns:
        a :class:`RefineResult`; its ``tgt_H_src`` is the start whenever ``refined`` is False.
    """
    prep = PreparedPair.of(src_img, tgt_img, prepared)
    run = begin(prep, tgt_H_src, max_side=max_side, max_shift_px=max_shift_px, max_shift_model_px=MAX_SHIFT_MODEL_PX,
                what="ECC refinement", result_type=RefineResult)
    H0, src_wh, tgt_wh, src_g, tgt_g, done = run.H0, run.src_wh, run.tgt_wh, run.src_g, run.tgt_g, run.done
    level = lambda f: prep.made(("ecc level", max_side, f), lambda: (_resized(src_g, f), _resized(tgt_g, f)))
    factors = pyramid_factors(max(src_g.shape + tgt_g.shape), min_level_side)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iters), float(eps))
    H = H0  # in the images' own pixels between levels
    try:
        for f in factors:
            s, t = level(f)
            W0 = geo.resize_H(H, src_wh, _wh(s), tgt_wh, _wh(t)).astype(np.float32)
            valid = None
            if src_mask is not None:  # ECC's mask marks valid pixels of its input image, the target
                m = cv2.resize((np.asarray(src_mask) >= 0.5).astype(np.uint8), _wh(s), interpolation=cv2.INTER_NEAREST)
                valid = cv2.warpPerspective(m, W0.astype(np.float64), _wh(t), flags=cv2.INTER_NEAREST)
                if int(valid.sum()) < MIN_MASK_PIXELS:
                    valid = None  # (nearly) everything masked: the mask says nothing usable
            _, W = cv2.findTransformECC(s, t, W0, cv2.MOTION_HOMOGRAPHY, criteria, valid, int(gauss_filt_size))
            H = geo.resize_H(W.astype(np.float64), _wh(s), src_wh, _wh(t), tgt_wh)
    except cv2.error as e:
        why = " ".join(str(e).split()).split(" error: ")[-1]
        return done(H0, False, "failed", f"ECC raised: {why}", levels=len(factors))
    if not geo.is_proper(H, src_wh):
        return done(H0, False, "failed", "ECC gave a non-finite or degenerate warp", levels=len(factors))
    shift = geo.overlap_shift(H0, H, src_wh, tgt_wh)
    if shift > run.max_shift_px:
        return done(H0, False, "diverged", f"the overlap moved {shift:.1f} px (limit {run.max_shift_px:.1f} px)",
                    shift_px=shift, levels=len(factors))

    # The guard's photometric check, on the finest level as ECC saw it (same pre-filter).
    k = int(gauss_filt_size)
    blur = (lambda a: cv2.GaussianBlur(a, (k, k), 0)) if k > 1 else (lambda a: a)  # noqa: E731
    s, t = blur(src_g), blur(tgt_g)
    before = ncc(s, t, geo.resize_H(H0, src_wh, _wh(s), tgt_wh, _wh(t)))[0]
    after = ncc(s, t, geo.resize_H(H, src_wh, _wh(s), tgt_wh, _wh(t)))[0]
    if after < before - ncc_tolerance:
        return done(H0, False, "worse", f"agreement went down (ncc {before:.4f} -> {after:.4f})",
                    ncc_before=before, ncc_after=after, shift_px=shift, levels=len(factors))
    return done(H, True, "ok", f"ncc {before:.4f} -> {after:.4f}, the overlap moved up to {shift:.2f} px",
                ncc_before=before, ncc_after=after, shift_px=shift, levels=len(factors))


# ----------------------------------------------------------------------------------------------
# feature-based initial estimate


@dataclass
class FeatureEstimate:
    """A feature-based ``tgt_H_src`` (images' own pixels), or why there is none.

    Attributes:
        tgt_H_src: ``(3, 3)`` float64, or None when no usable model was found.
        matches: ratio-test matches; inliers: RANSAC inliers among them.
        confident: enough inliers (>= :data:`FEATURE_MIN_INLIERS` and >= 25 % of the matches) for
            a usable homography (:func:`ihn_cli.geometry.homography_defect`).
        elapsed_ms: wall time.
    """

    tgt_H_src: np.ndarray | None
    matches: int
    inliers: int
    confident: bool
    elapsed_ms: float = 0.0


def feature_init(src_img, tgt_img, *, kind: str = "sift", max_side: int = MAX_SIDE) -> FeatureEstimate:
    """SIFT (or ORB) + Lowe's ratio test + RANSAC (:mod:`ihn_cli.features`' settings; the 3 px
    threshold at the working size) on 8-bit gray copies shrunk to ``max_side``.

    SIFT and ORB are rotation invariant, so this finds rotations up to 180 degrees and motions far
    beyond IHN's training range, where the images have enough texture.

    Returns a :class:`FeatureEstimate` with ``tgt_H_src`` in the images' own pixels.
    """
    t0 = time.perf_counter()
    src_g, _ = gray_float(src_img, max_side)
    tgt_g, _ = gray_float(tgt_img, max_side)
    to8 = lambda g: np.round(np.clip(g, 0, 1) * 255).astype(np.uint8)  # noqa: E731
    matches = F.match(to8(src_g), to8(tgt_g), kind)
    n_matches = 0 if matches is None else len(matches[0])
    W, n_in = F.fit_homography(matches, _wh(src_g))
    if W is None:
        return FeatureEstimate(None, n_matches, n_in, False, (time.perf_counter() - t0) * 1000.0)
    src_wh, tgt_wh = _wh(np.asarray(src_img)), _wh(np.asarray(tgt_img))
    H = geo.resize_H(W, _wh(src_g), src_wh, _wh(tgt_g), tgt_wh)
    confident = n_in >= FEATURE_MIN_INLIERS and n_in >= FEATURE_MIN_INLIER_RATIO * n_matches
    return FeatureEstimate(H, n_matches, n_in, bool(confident), (time.perf_counter() - t0) * 1000.0)


def model_frame_motion(tgt_H_src, src_wh, tgt_wh, size: int = 128) -> float:
    """How far ``tgt_H_src`` moves the corners in the network's ``size x size`` frame: the largest
    absolute corner displacement coordinate (the paper's ``rho`` measure), px."""
    Hm = geo.image_to_model_H(np.asarray(tgt_H_src, np.float64), src_wh, tgt_wh, (size, size))
    return float(np.max(np.abs(geo.H_to_disp(Hm, size, size))))


def choose_init(est: FeatureEstimate | None, mode: str, src_wh, tgt_wh, size: int = 128,
                motion_px: float = AUTO_MOTION_PX) -> tuple[np.ndarray | None, dict]:
    """The pre-warp for ``init=mode`` from a feature estimate (None for ``identity``).

    ``features``: the estimate whenever it is confident; ``auto``: only when it is confident and
    :func:`model_frame_motion` exceeds ``motion_px`` (in the ``size`` frame); else no pre-warp.

    Returns ``(tgt_H_src or None, info)`` with ``info = {"mode", "used", "inliers", "motion_px"}``
    (``used`` is ``"features"`` or ``"identity"``; inliers / motion_px None where not measured).
    """
    info = {"mode": mode, "used": "identity", "inliers": None, "motion_px": None}
    if mode == "identity" or est is None:
        return None, info
    if mode not in ("features", "auto"):
        raise ValueError(f"unknown init mode {mode!r}")
    info["inliers"] = int(est.inliers)
    if not est.confident:
        return None, info
    info["motion_px"] = model_frame_motion(est.tgt_H_src, src_wh, tgt_wh, size)
    if mode == "features" or info["motion_px"] > motion_px:
        info["used"] = "features"
        return est.tgt_H_src, info
    return None, info


def prewarp(src_rgb: np.ndarray, tgt_H_src, tgt_wh) -> np.ndarray:
    """The source seen in the target's frame (``(h_t, w_t, C)``, the source's dtype): the input
    the network gets after a feature-based start. Outside the source, the border is mirrored
    (``BORDER_REFLECT``), as in the training pairs of :mod:`ihn_cli.data`."""
    w, h = int(tgt_wh[0]), int(tgt_wh[1])
    out = cv2.warpPerspective(np.ascontiguousarray(src_rgb), np.asarray(tgt_H_src, np.float64), (w, h),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if src_rgb.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    return out
