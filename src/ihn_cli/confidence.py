"""How far to trust an answer: the estimated probability that it is within a pixel.

``score`` in [0, 1] (:func:`score`) is the estimated probability that the answer's mean corner
error is under 1 px in the target's pixels: a logistic function of the answer's evidence
(:func:`features`) with the coefficients :data:`CALIBRATION`, fitted by
``scripts/calibrate_confidence.py`` on validation pairs (128 x 128 pairs of the ``ihn compare``
protocol, pairs of the ``fullres`` and ``wide`` protocols, unrelated pairs; docs/confidence.md
measures how well it is calibrated, in and out of sample, and what ``--min-confidence`` keeps and
rejects). The
evidence is of one of two kinds (``evidence`` in the record):

* ``fullres``: the full-resolution refinement (:mod:`ihn_cli.fullres`) kept its answer. Its last
  level already measured how well the answer is supported, at no extra cost: the inlier cells'
  RMS residual to the fit (``residual_px``, target pixels: a fit that explains every cell's
  subpixel shift to a tenth of a pixel is itself that precise), their share of the matched cells
  (``inlier_fraction``) and their number (``inliers``); with ``ncc_highpass`` below.
* ``photometric``: any other answer (no refinement, ECC, or a full-resolution refinement that
  was refused and left the earlier answer standing): the images' agreement under the answer,
  measured here: ``ncc_highpass`` and the fine-scale peak, ``ncc_fine_peak`` and
  ``ncc_fine_peak_min``.

The measurements:

* ``ncc``: the zero-mean normalised cross-correlation between the source warped into the
  target's frame and the target, over their overlap (target pixels whose source position is
  inside the source), on grayscale copies shrunk to a long side of at most
  :data:`NCC_MAX_SIDE` px. 1 = identical up to brightness and contrast, ~0 = unrelated.
* ``ncc_highpass``: the same on high-passed copies (each minus its Gaussian blur, sigma
  :data:`HIGHPASS_SIGMA_MODEL_PX` px of the network's 128 frame, scaled to the working size).
  Photographs are dominated by low frequencies, so the plain ncc stays high for estimates that
  are several pixels off; without them it drops to ~0 as soon as the images are misaligned.
* ``overlap``: the overlap's share of the target's area.
* ``ncc_fine`` (``photometric`` evidence only, else None): the ncc of high-passed copies at a
  long side of at most :data:`FINE_MAX_SIDE` px, sigma :data:`FINE_SIGMA_PX` px: it sees
  misalignment at the scale of a pixel.
* ``ncc_fine_peak``: ``ncc_fine`` minus the best ``ncc_fine`` of the answer moved by 1 px
  (target pixels) left, right, up or down: positive when the answer sits on the agreement's peak,
  at most about zero when it is a pixel or more off. ``ncc_fine_min``, ``ncc_fine_peak_min``: the
  same, the worst of the target's four quadrants.
* ``fb_error_px`` (mode ``full`` only, else None): the forward-backward error. The pair is aligned
  both ways, ``tgt_H_src`` and ``src_H_tgt`` (the two directions go through the network in one
  batch), and ``tgt_H_src @ src_H_tgt``, which maps the target onto itself, should be the
  identity: the mean distance by which it moves the target's four corners, in target pixels
  (null when the backward estimate failed). It is reported, not scored: on the validation pairs
  it did not improve the score (docs/confidence.md), so ``fast`` and ``full`` give the same score.

An overlap under :data:`MIN_OVERLAP` scores 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as geo
from .photometric import gray_float, highpass, ncc
from .pipeline import CONFIDENCES

__all__ = [
    "STATUSES",
    "OK_SCORE",
    "FAILED_SCORE",
    "status",
    "MODES",
    "EVIDENCE",
    "NCC_MAX_SIDE",
    "HIGHPASS_SIGMA_MODEL_PX",
    "MIN_OVERLAP",
    "FINE_MAX_SIDE",
    "FINE_SIGMA_PX",
    "RESIDUAL_FLOOR_PX",
    "FEATURES",
    "CALIBRATION",
    "Confidence",
    "ncc",
    "fb_error",
    "highpass",
    "fine_agreement",
    "evidence_of",
    "measure",
    "features",
    "score",
    "assess",
]

#: ``none``: no confidence; ``fast``: the score; ``full``: the score and the forward-backward error.
MODES = CONFIDENCES
#: The kinds of evidence a score is computed from (see the module's docstring).
EVIDENCE = ("fullres", "photometric")
#: Long side cap, px, of the grayscale copies ncc is computed on.
NCC_MAX_SIDE = 256
#: The high-pass filter's sigma, px of the 128 px frame.
HIGHPASS_SIGMA_MODEL_PX = 4.0
#: Below this share of the target's area in the overlap, nothing is trusted (score 0).
MIN_OVERLAP = 0.05
#: The fine high-pass ncc works on gray copies of at most this long side, px ...
FINE_MAX_SIDE = 1024
#: ... high-passed with this sigma, px of those copies.
FINE_SIGMA_PX = 1.0
#: The refinement's residual enters the score as ``log(RESIDUAL_FLOOR_PX + residual_px)``.
RESIDUAL_FLOOR_PX = 0.05
# Fewer overlapping pixels than this and an ncc is undefined (0).
_MIN_PIXELS = 16
#: The score's inputs per kind of evidence, as :func:`features` computes them.
FEATURES = {
    "fullres": ("ncc_highpass", f"log({RESIDUAL_FLOOR_PX} + residual_px)", "inlier_fraction", "log(inliers)"),
    "photometric": ("ncc_highpass", "ncc_fine_peak", "ncc_fine_peak_min"),
}
#: The score's logistic coefficients per kind of evidence, ``(intercept, *weights of features())``,
#: fitted by ``scripts/calibrate_confidence.py`` (docs/confidence.md).
CALIBRATION = {
    "fullres": (-10.3503, 0.1171, -3.5461, 1.2385, 2.9546),
    "photometric": (-4.2553, 4.6611, 5.7342, 10.6601),
}


#: What a record's ``status`` says of its answer.
STATUSES = ("ok", "doubtful", "failed")
#: An answer scoring at least this is ``ok``: the calibrated ``--min-confidence`` of
#: docs/confidence.md (it kept 99.7 % of the validation answers under 1 px and rejected most of
#: those worse than 3 px).
OK_SCORE = 0.32
#: An answer scoring under this is ``failed``: under 2 % likely to be within a pixel (unrelated
#: images, or a start the refinement could not rescue).
FAILED_SCORE = 0.02


def status(score: float | None) -> str | None:
    """``ok``, ``doubtful`` or ``failed`` for a confidence ``score`` (None: no score, no status)."""
    if score is None:
        return None
    return "ok" if score >= OK_SCORE else ("failed" if score < FAILED_SCORE else "doubtful")


@dataclass
class Confidence:
    """One answer's confidence (see the module's docstring for each field; None: not measured)."""

    mode: str
    score: float
    evidence: str
    ncc: float
    ncc_highpass: float
    overlap: float
    ncc_fine: float | None = None
    ncc_fine_peak: float | None = None
    ncc_fine_min: float | None = None
    ncc_fine_peak_min: float | None = None
    fb_error_px: float | None = None

    def to_dict(self) -> dict:
        opt = lambda v: None if v is None else float(v)  # noqa: E731
        return {
            "mode": self.mode,
            "score": float(self.score),
            "evidence": self.evidence,
            "ncc": float(self.ncc),
            "ncc_highpass": float(self.ncc_highpass),
            "ncc_fine": opt(self.ncc_fine),
            "ncc_fine_peak": opt(self.ncc_fine_peak),
            "ncc_fine_min": opt(self.ncc_fine_min),
            "ncc_fine_peak_min": opt(self.ncc_fine_peak_min),
            "overlap": float(self.overlap),
            "fb_error_px": opt(self.fb_error_px),
        }


def fb_error(tgt_H_src, src_H_tgt, tgt_wh) -> float:
    """Forward-backward error: the mean distance, target pixels, by which ``tgt_H_src @ src_H_tgt``
    (target -> source -> target) moves the four corners of the ``tgt_wh = (w, h)`` target.
    0 for an exact inverse pair; ``inf`` when the product is not finite."""
    P = np.asarray(tgt_H_src, np.float64) @ np.asarray(src_H_tgt, np.float64)
    w, h = int(tgt_wh[0]), int(tgt_wh[1])
    c = geo.image_corners(h, w)
    with np.errstate(all="ignore"):
        moved = geo.project(P, c)
        err = float(np.mean(np.linalg.norm(moved - c, axis=1)))
    return err if np.isfinite(err) else float("inf")


def evidence_of(refine: dict | None) -> str:
    """``fullres`` when ``refine`` (the record's ``refine_status`` as ``status`` and its
    ``refine_stats``) says the full-resolution refinement kept its answer, else ``photometric``."""
    if refine is not None and refine.get("status") == "ok" and refine.get("residual_px") is not None:
        return "fullres"
    return "photometric"


def features(m: dict, evidence: str) -> list[float]:
    """The score's inputs, :data:`FEATURES` ``[evidence]``, from ``m``: the measurements by name
    (as :meth:`Confidence.to_dict` gives them) and, for ``fullres``, the refinement's
    ``residual_px``, ``inlier_fraction`` and ``inliers``."""
    if evidence == "fullres":
        return [float(m["ncc_highpass"]), float(np.log(RESIDUAL_FLOOR_PX + float(m["residual_px"]))),
                float(m["inlier_fraction"]), float(np.log(max(int(m["inliers"]), 1)))]
    return [float(m["ncc_highpass"]), float(m["ncc_fine_peak"]), float(m["ncc_fine_peak_min"])]


def score(m: dict, evidence: str) -> float:
    """The calibrated score in [0, 1] of the measurements ``m`` (see :func:`features`): 0 when
    the overlap is under :data:`MIN_OVERLAP`."""
    if m["overlap"] < MIN_OVERLAP:
        return 0.0
    c = CALIBRATION[evidence]
    z = c[0] + float(np.dot(c[1:], features(m, evidence)))
    return float(1.0 / (1.0 + np.exp(-z)))


def measure(src_img, tgt_img, tgt_H_src, *, fine: bool, src_H_tgt=None) -> dict:
    """The measurements of ``tgt_H_src`` (see the module's docstring), by name: ``ncc``,
    ``ncc_highpass``, ``overlap``; the four fine-scale ones when ``fine`` (else None); and
    ``fb_error_px`` when ``src_H_tgt`` is given (None otherwise, or when not finite).

    Args:
        src_img, tgt_img: the images (any layout ``to_rgb_float`` takes, or ``(h, w)`` float32 gray).
        tgt_H_src: ``(3, 3)`` in the images' own pixels.
        src_H_tgt: the pair's estimate in the other direction, or None.
    """
    src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
    tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
    src_img, tgt_img = _gray(src_img), _gray(tgt_img)
    s, _ = gray_float(src_img, NCC_MAX_SIDE)
    t, _ = gray_float(tgt_img, NCC_MAX_SIDE)
    # The small copies stand in for the images: H re-expressed between their frames.
    H = geo.resize_H(np.asarray(tgt_H_src, np.float64), src_wh, (s.shape[1], s.shape[0]), tgt_wh,
                     (t.shape[1], t.shape[0]))
    value, overlap = ncc(s, t, H)
    sigma_s = HIGHPASS_SIGMA_MODEL_PX * max(s.shape) / 128.0
    sigma_t = HIGHPASS_SIGMA_MODEL_PX * max(t.shape) / 128.0
    value_hp, _ = ncc(highpass(s, sigma_s), highpass(t, sigma_t), H)
    m = {"ncc": value, "ncc_highpass": value_hp, "overlap": overlap}
    if fine:
        m.update(fine_agreement(src_img, tgt_img, tgt_H_src))
    else:
        m.update(ncc_fine=None, ncc_fine_peak=None, ncc_fine_min=None, ncc_fine_peak_min=None)
    fb = None if src_H_tgt is None else fb_error(tgt_H_src, src_H_tgt, tgt_wh)
    m["fb_error_px"] = fb if fb is not None and np.isfinite(fb) else None  # JSON has no infinity
    return m


def assess(src_img, tgt_img, tgt_H_src, mode: str = "fast", src_H_tgt=None, refine: dict | None = None
           ) -> Confidence | None:
    """The :class:`Confidence` of ``tgt_H_src`` (None for mode ``none``).

    Args:
        src_img, tgt_img: the images (any layout ``to_rgb_float`` takes, or ``(h, w)`` float32 gray).
        tgt_H_src: ``(3, 3)`` in the images' own pixels.
        mode: ``fast`` or ``full`` (which also reports the forward-backward error of ``src_H_tgt``,
            the pair's estimate in the other direction, or None when that one failed).
        refine: what the refinement said about this answer, ``{"status", "patches", "inliers",
            "inlier_fraction", "residual_px"}`` (the record's ``refine_status`` and
            ``refine_stats``), or None; see :func:`evidence_of`.
    """
    if mode not in MODES:
        raise ValueError(f"unknown confidence mode {mode!r}")
    if mode == "none":
        return None
    evidence = evidence_of(refine)
    m = measure(src_img, tgt_img, tgt_H_src, fine=evidence == "photometric",
                src_H_tgt=src_H_tgt if mode == "full" else None)
    value = score({**(refine or {}), **m}, evidence)
    return Confidence(mode, value, evidence, **m)


def fine_agreement(src_img, tgt_img, tgt_H_src) -> dict:
    """The fine-scale agreement of an estimate (see the module's docstring): ``{"ncc_fine",
    "ncc_fine_peak", "ncc_fine_min", "ncc_fine_peak_min"}``, the last two the smallest over the
    target's four quadrants (those with at least 5 % of their pixels in the overlap; the
    whole-image values when none has), so that a corner that is off shows even when the middle
    agrees. All five positions (the answer and its four 1 px moves) are compared on the same
    pixels: the overlap less a one-pixel border.

    Args:
        src_img, tgt_img: the images (any layout ``to_rgb_float`` takes, or ``(h, w)`` float32 gray).
        tgt_H_src: ``(3, 3)`` in the images' own pixels; the peak's 1 px moves are target pixels.
    """
    src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
    tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
    s, _ = gray_float(_gray(src_img), FINE_MAX_SIDE)
    t, _ = gray_float(_gray(tgt_img), FINE_MAX_SIDE)
    hs, ht = highpass(s, FINE_SIGMA_PX), highpass(t, FINE_SIGMA_PX)
    size = (t.shape[1], t.shape[0])
    h, w = t.shape
    quads = [(slice(i * h // 2, (i + 1) * h // 2), slice(j * w // 2, (j + 1) * w // 2))
             for i in range(2) for j in range(2)]
    to_fine = lambda H_: geo.resize_H(H_, src_wh, (s.shape[1], s.shape[0]), tgt_wh, size)  # noqa: E731
    H = np.asarray(tgt_H_src, np.float64)
    if not np.all(np.isfinite(to_fine(H))):
        return {"ncc_fine": 0.0, "ncc_fine_peak": 0.0, "ncc_fine_min": 0.0, "ncc_fine_peak_min": 0.0}
    inside = cv2.warpPerspective(np.ones_like(hs), to_fine(H), size, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT) > 0.999
    valid = cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                      borderValue=0).astype(np.float32)
    n = [float(valid[q].sum()) for q in quads]
    area = [(q[0].stop - q[0].start) * (q[1].stop - q[1].start) for q in quads]
    b = ht * valid
    sb = [float(b[q].sum(dtype=np.float64)) for q in quads]
    sbb = [float((b[q] * b[q]).sum(dtype=np.float64)) for q in quads]

    def at(H_) -> list:
        """The ncc on the whole overlap, then per quadrant (None: too little overlap)."""
        a = cv2.warpPerspective(hs, to_fine(H_), size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) * valid
        sums = [(float(a[q].sum(dtype=np.float64)), float((a[q] * a[q]).sum(dtype=np.float64)),
                 float((a[q] * b[q]).sum(dtype=np.float64))) for q in quads]
        parts = [(n[k], *sums[k], sb[k], sbb[k]) for k in range(4)]
        whole = tuple(map(sum, zip(*parts)))
        out = []
        for k, (nk, sa, saa, sab, sbk, sbbk) in enumerate([whole] + parts):
            if nk < (_MIN_PIXELS if k == 0 else max(_MIN_PIXELS, 0.05 * area[k - 1])):
                out.append(0.0 if k == 0 else None)
                continue
            cov, va, vb = sab - sa * sbk / nk, saa - sa * sa / nk, sbbk - sbk * sbk / nk
            den = np.sqrt(max(va, 0.0) * max(vb, 0.0))
            out.append(float(cov / den) if np.isfinite(den) and den >= 1e-12 * nk else 0.0)
        return out

    here = at(H)
    moved = [at(np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]]) @ H)
             for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1))]
    peaks = [None if here[k] is None or any(m[k] is None for m in moved) else here[k] - max(m[k] for m in moved)
             for k in range(5)]
    use = [k for k in range(1, 5) if peaks[k] is not None] or [0]
    return {"ncc_fine": here[0], "ncc_fine_peak": peaks[0] if peaks[0] is not None else 0.0,
            "ncc_fine_min": min(here[k] for k in use), "ncc_fine_peak_min": min(peaks[k] for k in use)}


def _gray(img) -> np.ndarray:
    """The image as ``(h, w)`` float32 gray in [0, 1] at its own size, converted once for all the
    measurements (a uint8 gray image is divided by 255: what its RGB copy would give)."""
    a = np.asarray(img)
    if a.ndim == 2 and a.dtype == np.uint8:
        return a.astype(np.float32) * np.float32(1.0 / 255.0)
    return gray_float(a)[0]
