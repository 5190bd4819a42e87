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

``score`` in [0, 1] (:func:`combine`): ``1 - exp(-max(ncc_highpass, 0) / NCC_SCALE)`` (0 when
the overlap is below :data:`MIN_OVERLAP`), times, in ``full`` mode,
``1 / (1 + (fb / FB_SCALE_MODEL_PX)^2)`` with ``fb`` the forward-backward error re-expressed in
the network's 128 px frame. A score of 0.5 is a high-pass ncc of about 0.14 (and no
forward-backward error). How well the score separates right from wrong answers, and what a
threshold keeps, is measured in ``docs/refine.md``.

A network that answers the identity for everything is perfectly forward-backward consistent;
the ncc is what catches it, which is why the score multiplies the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry as geo
from .photometric import gray_float, highpass, ncc
from .pipeline import CONFIDENCES

__all__ = [
    "MODES",
    "NCC_MAX_SIDE",
    "HIGHPASS_SIGMA_MODEL_PX",
    "NCC_SCALE",
    "MIN_OVERLAP",
    "FB_SCALE_MODEL_PX",
    "Confidence",
    "ncc",
    "fb_error",
    "highpass",
    "combine",
    "assess",
]

#: ``none``: no confidence; ``fast``: ncc only; ``full``: ncc and the forward-backward error.
MODES = CONFIDENCES
#: Long side cap, px, of the grayscale copies ncc is computed on.
NCC_MAX_SIDE = 512
#: The high-pass filter's sigma, px of the 128 px frame.
HIGHPASS_SIGMA_MODEL_PX = 4.0
#: The high-pass ncc at which the photometric part of the score is 1 - 1/e (0.63).
NCC_SCALE = 0.2
#: Below this share of the target's area in the overlap, ncc is not trusted (score 0).
MIN_OVERLAP = 0.05
#: The forward-backward error, px of the 128 px frame, at which the score is halved.
FB_SCALE_MODEL_PX = 5.0


@dataclass
class Confidence:
    """One estimate's confidence (see the module's docstring for each field)."""

    mode: str
    score: float
    ncc: float
    ncc_highpass: float
    overlap: float
    fb_error_px: float | None = None

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "score": float(self.score),
            "ncc": float(self.ncc),
            "ncc_highpass": float(self.ncc_highpass),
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


def combine(ncc_highpass: float, overlap: float, fb_error_px: float | None = None, tgt_wh=None) -> float:
    """The score in [0, 1] from the measurements (see the module's docstring)."""
    if overlap < MIN_OVERLAP:
        return 0.0
    score = 1.0 - float(np.exp(-max(float(ncc_highpass), 0.0) / NCC_SCALE))
    if fb_error_px is not None:
        if not np.isfinite(fb_error_px):
            return 0.0
        fb_model = fb_error_px * 128.0 / max(int(tgt_wh[0]), int(tgt_wh[1]))
        score /= 1.0 + (fb_model / FB_SCALE_MODEL_PX) ** 2
    return float(min(max(score, 0.0), 1.0))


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
    fb = None
    if mode == "full":
        fb = float("inf") if src_H_tgt is None else fb_error(tgt_H_src, src_H_tgt, tgt_wh)
    score = combine(value_hp, overlap, fb, tgt_wh)
    if fb is not None and not np.isfinite(fb):
        fb = None  # JSON has no infinity; the score (0) says it
    return Confidence(mode, score, value, value_hp, overlap, fb)


#: The fine high-pass ncc works on gray copies of at most this long side, px ...
FINE_MAX_SIDE = 1024
#: ... high-passed with this sigma, px of those copies: it sees misalignment at the 1 px scale.
FINE_SIGMA_PX = 1.0


def ncc_fine(src_img, tgt_img, tgt_H_src) -> float:
    """The ncc (:func:`ncc`) of high-passed gray copies (sigma :data:`FINE_SIGMA_PX`) at a long side
    of at most :data:`FINE_MAX_SIDE` px: near 1 when the images agree to a pixel, falling fast with
    misalignment beyond one (and lower on noisy or blurred images, whatever the alignment)."""

    src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
    tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
    s, _ = gray_float(src_img, FINE_MAX_SIDE)
    t, _ = gray_float(tgt_img, FINE_MAX_SIDE)
    H = geo.resize_H(np.asarray(tgt_H_src, np.float64), src_wh, (s.shape[1], s.shape[0]), tgt_wh,
                     (t.shape[1], t.shape[0]))
    return ncc(highpass(s, FINE_SIGMA_PX), highpass(t, FINE_SIGMA_PX), H)[0]
