"""How far to trust an estimate: photometric agreement and forward-backward consistency.

The measurements, and a score that combines them:

* ``ncc``: the zero-mean normalised cross-correlation between the source warped into the
  target's frame and the target, over their overlap (target pixels whose source position is
  inside the source), on grayscale copies shrunk to a long side of at most
  :data:`NCC_MAX_SIDE` px. 1 = identical up to brightness and contrast, ~0 = unrelated.
* ``ncc_highpass``: the same on high-passed copies (each minus its Gaussian blur, sigma
  :data:`HIGHPASS_SIGMA_MODEL_PX` px of the network's 128 frame, scaled to the working size).
  Photographs are dominated by low frequencies, so the plain ncc stays high for estimates that
  are several pixels off; without them it drops
  to ~0 as soon as the images are misaligned, which is what separates right from wrong.
* ``overlap``: the overlap's share of the target's area.
* ``fb_error_px`` (mode ``full`` only): the forward-backward error. The pair is aligned both
  ways, ``tgt_H_src`` and ``src_H_tgt`` (the two directions go through the network in one
  batch), and ``tgt_H_src @ src_H_tgt``, which maps the target onto itself, should be the
  identity: the mean distance by which it moves the target's four corners, in target pixels.
  (In :class:`ihn_cli.api.Aligner`, ``tgt_H_src`` is the answer, after ECC when it was refined,
  and ``src_H_tgt`` the network's backward estimate, not refined: ECC's cost is not doubled.)

* ``ncc_fine``: the ncc of high-passed copies at a long side of at most :data:`FINE_MAX_SIDE`
  px, sigma :data:`FINE_SIGMA_PX` px: it sees misalignment at the scale of a pixel.
* ``ncc_fine_peak``: ``ncc_fine`` minus the best ``ncc_fine`` of the answer moved by 1 px
  (target pixels) left, right, up or down: positive when the answer sits on the agreement's peak,
  at most about zero when it is a pixel or more off, whatever the images' noise or blur.

``score`` in [0, 1] (:func:`score`) is the estimated probability that the answer's mean corner
error is under 1 px in the target's pixels: a logistic function of :func:`features` (the
high-pass, fine and peak ncc; in ``full`` mode also the log of the forward-backward error in px
of the network's 128 frame) with the coefficients :data:`CALIBRATION`, fitted by
``scripts/calibrate_confidence.py`` on validation pairs (128 x 128 pairs of the ``ihn compare``
protocol, full-resolution pairs, unrelated pairs; docs/confidence.md measures how well it is
calibrated and what ``--min-confidence`` keeps and rejects). An overlap under
:data:`MIN_OVERLAP`, or in ``full`` mode a failed backward estimate, scores 0.

A network that answers the identity for everything is perfectly forward-backward consistent;
the ncc terms are what catch it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as geo
from .photometric import gray_float, highpass, ncc
from .pipeline import CONFIDENCES

__all__ = [
    "MODES",
    "NCC_MAX_SIDE",
    "HIGHPASS_SIGMA_MODEL_PX",
    "MIN_OVERLAP",
    "FINE_MAX_SIDE",
    "FINE_SIGMA_PX",
    "FB_FLOOR_MODEL_PX",
    "FEATURES",
    "CALIBRATION",
    "Confidence",
    "ncc",
    "fb_error",
    "highpass",
    "fine_agreement",
    "features",
    "score",
    "assess",
]

#: ``none``: no confidence; ``fast``: ncc only; ``full``: ncc and the forward-backward error.
MODES = CONFIDENCES
#: Long side cap, px, of the grayscale copies ncc is computed on.
NCC_MAX_SIDE = 512
#: The high-pass filter's sigma, px of the 128 px frame.
HIGHPASS_SIGMA_MODEL_PX = 4.0
#: Below this share of the target's area in the overlap, ncc is not trusted (score 0).
MIN_OVERLAP = 0.05
#: The fine high-pass ncc works on gray copies of at most this long side, px ...
FINE_MAX_SIDE = 1024
#: ... high-passed with this sigma, px of those copies.
FINE_SIGMA_PX = 1.0
# Fewer overlapping pixels than this and an ncc is undefined (0).
_MIN_PIXELS = 16
#: The forward-backward feature is ``log(FB_FLOOR_MODEL_PX + fb)``, fb in px of the 128 frame.
FB_FLOOR_MODEL_PX = 0.05
#: The measurements the score is a function of (and, in ``full`` mode, the forward-backward error).
FEATURES = ("ncc_highpass", "ncc_fine_peak", "ncc_fine_peak_min")
#: The score's logistic coefficients per mode, ``(intercept, *weights of features())``, fitted
#: by ``scripts/calibrate_confidence.py`` (docs/confidence.md).
CALIBRATION = {
    "fast": (-8.3454, 9.9182, 4.1552, 24.2877),
    "full": (-7.3803, 8.0932, 6.1163, 25.3986, -0.4307),
}


@dataclass
class Confidence:
    """One estimate's confidence (see the module's docstring for each field)."""

    mode: str
    score: float
    ncc: float
    ncc_highpass: float
    overlap: float
    ncc_fine: float
    ncc_fine_peak: float
    ncc_fine_min: float
    ncc_fine_peak_min: float
    fb_error_px: float | None = None

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "score": float(self.score),
            "ncc": float(self.ncc),
            "ncc_highpass": float(self.ncc_highpass),
            "ncc_fine": float(self.ncc_fine),
            "ncc_fine_peak": float(self.ncc_fine_peak),
            "ncc_fine_min": float(self.ncc_fine_min),
            "ncc_fine_peak_min": float(self.ncc_fine_peak_min),
            "overlap": float(self.overlap),
            "fb_error_px": None if self.fb_error_px is None else float(self.fb_error_px),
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


def features(m: dict, mode: str) -> list[float]:
    """The score's inputs, :data:`FEATURES` from ``m``, and in ``full`` mode
    ``log(FB_FLOOR_MODEL_PX + fb)`` with ``fb`` the forward-backward error in px of the 128 frame.

    ``m`` holds the measurements by name (as :meth:`Confidence.to_dict` gives them) and, for
    ``full``, ``tgt_wh``; its ``fb_error_px`` must be finite there."""
    f = [float(m[name]) for name in FEATURES]
    if mode == "full":
        fb_model = float(m["fb_error_px"]) * 128.0 / max(int(m["tgt_wh"][0]), int(m["tgt_wh"][1]))
        f.append(float(np.log(FB_FLOOR_MODEL_PX + fb_model)))
    return f


def score(m: dict, mode: str) -> float:
    """The calibrated score in [0, 1] of the measurements ``m`` (see :func:`features`): 0 when
    the overlap is under :data:`MIN_OVERLAP` or, in ``full`` mode, the forward-backward error is
    missing or not finite."""
    if m["overlap"] < MIN_OVERLAP:
        return 0.0
    if mode == "full" and (m["fb_error_px"] is None or not np.isfinite(m["fb_error_px"])):
        return 0.0
    c = CALIBRATION[mode]
    z = c[0] + float(np.dot(c[1:], features(m, mode)))
    return float(1.0 / (1.0 + np.exp(-z)))


def assess(src_img, tgt_img, tgt_H_src, mode: str = "fast", src_H_tgt=None) -> Confidence | None:
    """The :class:`Confidence` of ``tgt_H_src`` (None for mode ``none``).

    Args:
        src_img, tgt_img: the images (any layout ``to_rgb_float`` takes, or ``(h, w)`` float32 gray).
        tgt_H_src: ``(3, 3)`` in the images' own pixels.
        mode: ``fast`` (the two ncc) or ``full`` (and the forward-backward error; needs ``src_H_tgt``,
            the pair's estimate in the other direction, or None when that one failed: score 0).
    """
    if mode not in MODES:
        raise ValueError(f"unknown confidence mode {mode!r}")
    if mode == "none":
        return None
    src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
    tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
    s, _ = gray_float(src_img, NCC_MAX_SIDE)
    t, _ = gray_float(tgt_img, NCC_MAX_SIDE)
    # The small copies stand in for the images: H re-expressed between their frames.
    H = geo.resize_H(np.asarray(tgt_H_src, np.float64), src_wh, (s.shape[1], s.shape[0]), tgt_wh,
                     (t.shape[1], t.shape[0]))
    value, overlap = ncc(s, t, H)
    sigma_s = HIGHPASS_SIGMA_MODEL_PX * max(s.shape) / 128.0
    sigma_t = HIGHPASS_SIGMA_MODEL_PX * max(t.shape) / 128.0
    value_hp, _ = ncc(highpass(s, sigma_s), highpass(t, sigma_t), H)
    fine = fine_agreement(src_img, tgt_img, tgt_H_src)
    fb = None
    if mode == "full" and src_H_tgt is not None:
        fb = fb_error(tgt_H_src, src_H_tgt, tgt_wh)
        if not np.isfinite(fb):
            fb = None  # JSON has no infinity; the score (0) says it
    m = {"ncc_highpass": value_hp, **fine, "overlap": overlap, "fb_error_px": fb, "tgt_wh": tgt_wh}
    return Confidence(mode, score(m, mode), value, value_hp, overlap, fine["ncc_fine"], fine["ncc_fine_peak"],
                      fine["ncc_fine_min"], fine["ncc_fine_peak_min"], fb)


def fine_agreement(src_img, tgt_img, tgt_H_src) -> dict:
    """The fine-scale agreement of an estimate (see the module's docstring): ``{"ncc_fine",
    "ncc_fine_peak", "ncc_fine_min", "ncc_fine_peak_min"}``, the last two the smallest over the
    target's four quadrants (those with at least 5 % of their pixels in the overlap; the
    whole-image values when none has), so that a corner that is off shows even when the middle
    agrees.

    Args:
        src_img, tgt_img: the images (any layout ``to_rgb_float`` takes, or ``(h, w)`` float32 gray).
        tgt_H_src: ``(3, 3)`` in the images' own pixels; the peak's 1 px moves are target pixels.
    """
    src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
    tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
    s, _ = gray_float(src_img, FINE_MAX_SIDE)
    t, _ = gray_float(tgt_img, FINE_MAX_SIDE)
    hs, ht = highpass(s, FINE_SIGMA_PX), highpass(t, FINE_SIGMA_PX)
    size = (t.shape[1], t.shape[0])
    h, w = t.shape
    blocks = [(slice(0, h), slice(0, w))] + [(slice(i * h // 2, (i + 1) * h // 2), slice(j * w // 2, (j + 1) * w // 2))
                                             for i in range(2) for j in range(2)]

    def at(H) -> list:
        """The ncc on the whole overlap, then per quadrant (None: too little overlap)."""
        Hw = geo.resize_H(H, src_wh, (s.shape[1], s.shape[0]), tgt_wh, size)
        if not np.all(np.isfinite(Hw)):
            return [0.0] + [None] * 4
        warped = cv2.warpPerspective(hs, Hw, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        valid = cv2.warpPerspective(np.ones_like(hs), Hw, size, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT) > 0.999
        out = []
        for k, sl in enumerate(blocks):
            v = valid[sl]
            n = int(v.sum())
            if n < max(_MIN_PIXELS, 0.05 * v.size * (k > 0)):
                out.append(0.0 if k == 0 else None)
                continue
            a = warped[sl][v].astype(np.float64)
            b = ht[sl][v].astype(np.float64)
            a -= a.mean()
            b -= b.mean()
            den = np.sqrt((a * a).sum() * (b * b).sum())
            out.append(float((a * b).sum() / den) if np.isfinite(den) and den >= 1e-12 * n else 0.0)
        return out

    H = np.asarray(tgt_H_src, np.float64)
    here = at(H)
    moved = [at(np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]]) @ H)
             for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1))]
    peaks = [None if here[k] is None or any(m[k] is None for m in moved) else here[k] - max(m[k] for m in moved)
             for k in range(5)]
    quads = [k for k in range(1, 5) if peaks[k] is not None] or [0]
    return {"ncc_fine": here[0], "ncc_fine_peak": peaks[0] if peaks[0] is not None else 0.0,
            "ncc_fine_min": min(here[k] for k in quads), "ncc_fine_peak_min": min(peaks[k] for k in quads)}
