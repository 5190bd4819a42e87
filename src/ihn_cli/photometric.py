"""Photometric agreement of two images under a homography, and the grayscale copies it works on.

Shared by the ECC guard (:mod:`ihn_cli.refine`), the pass guard (:mod:`ihn_cli.api`) and the
confidence score (:mod:`ihn_cli.confidence`). Conventions are :mod:`ihn_cli.geometry`'s:
``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the target pixel it shows; sizes ``(w, h)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import geometry as geo

__all__ = ["gray_float", "ncc", "highpass"]

# Fewer valid pixels than this, or a flat image, and ncc is undefined: reported as 0.
_MIN_PIXELS = 16


def gray_float(img, max_side: int | None = None) -> tuple[np.ndarray, float]:
    """An image (any layout :func:`ihn_cli.imageio.to_rgb_float` takes) as ``(h', w')`` float32 gray
    in [0, 1], shrunk by area averaging so that its long side is at most ``max_side``.

    Returns ``(gray, factor)`` with ``factor = w' / w`` (1.0 when not shrunk).
    """
    from .imageio import to_rgb_float  # PIL and the image readers, only when an image needs converting

    a = np.asarray(img)
    if a.ndim == 2 and a.dtype == np.float32:
        gray = a
    else:
        gray = cv2.cvtColor(to_rgb_float(a), cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    if max_side is None or max(h, w) <= max_side:
        return np.ascontiguousarray(gray), 1.0
    f = max_side / max(h, w)
    size = (max(1, round(w * f)), max(1, round(h * f)))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA), size[0] / w


def ncc(src_img, tgt_img, tgt_H_src, *, max_side: int | None = None) -> tuple[float, float]:
    """Photometric agreement of an estimate.

    Args:
        src_img, tgt_img: the images (any layout ``to_rgb_float`` takes, or ``(h, w)`` float32 gray).
        tgt_H_src: ``(3, 3)`` in the images' own pixels.
        max_side: shrink the gray copies to this long side first (None = as they are).
    Returns:
        ``(ncc, overlap)``: the zero-mean normalised cross-correlation on the overlap, in [-1, 1]
        (0.0 when undefined: fewer than 16 overlapping pixels, or no contrast), and the overlap's
        share of the target's area, in [0, 1].
    """
    src_wh = (int(np.shape(src_img)[1]), int(np.shape(src_img)[0]))
    tgt_wh = (int(np.shape(tgt_img)[1]), int(np.shape(tgt_img)[0]))
    s, _ = gray_float(src_img, max_side)
    t, _ = gray_float(tgt_img, max_side)
    H = geo.resize_H(np.asarray(tgt_H_src, np.float64), src_wh, (s.shape[1], s.shape[0]), tgt_wh,
                     (t.shape[1], t.shape[0]))
    if not np.all(np.isfinite(H)):
        return 0.0, 0.0
    size = (t.shape[1], t.shape[0])
    warped = cv2.warpPerspective(s, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # A target pixel is in the overlap when all its interpolation taps come from inside the source.
    inside = cv2.warpPerspective(np.ones_like(s), H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0)
    valid = inside > 0.999
    n = int(valid.sum())
    overlap = n / float(t.size)
    if n < _MIN_PIXELS:
        return 0.0, overlap
    a = warped[valid].astype(np.float64)
    b = t[valid].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    if not np.isfinite(den) or den < 1e-12 * n:
        return 0.0, overlap
    value = float((a * b).sum() / den)
    return (value if np.isfinite(value) else 0.0), overlap


def highpass(gray: np.ndarray, sigma: float) -> np.ndarray:
    """``gray`` minus its Gaussian blur of ``sigma`` px (reflected border): ``(h, w)`` float32."""
    g = np.asarray(gray, np.float32)
    return g - cv2.GaussianBlur(g, (0, 0), float(sigma), borderType=cv2.BORDER_REFLECT)
