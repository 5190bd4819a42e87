"""Placement starts: where a low-resolution copy of one image, shrunk and turned, best matches the
other (:func:`placement_starts`), for pairs where one image is a magnified detail of the other and
the overlap is a small part of the wider view, so that neither the features nor the network from
the images' centres find it.

Each placement compares gradient magnitudes by a normalised cross-correlation that counts only the
pixels both images have (:func:`masked_ncc`): the detail may lie partly outside the wider view.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..prepared import PreparedPair
from .cells import scaled

__all__ = [
    "PLACE_ANGLES",
    "PLACE_LOCAL",
    "PLACE_MIN_OVERLAP",
    "PLACE_SCALES",
    "PLACE_SIDE",
    "PLACE_TOP",
    "masked_ncc",
    "placement_starts",
    "placements",
    "refine_placement",
]

#: The wider image's working copy: its long side, px.
PLACE_SIDE = 192
#: The detail's scale in the wider image (its px per the detail's px) and its turns (degrees,
#: counter-clockwise on screen): a detail magnified 2 to 3 times, at any rotation to within 22.5 deg.
PLACE_SCALES = (1 / 3, 1 / 2.5, 1 / 2)
PLACE_ANGLES = tuple(range(0, 360, 45))
#: A placement counts only where at least this share of the shrunk detail lies on the wider image.
PLACE_MIN_OVERLAP = 0.4
#: The placements kept each way, those with the highest correlation (one per scale and turn at
#: most), each then searched again near its scale and turn, in steps (degrees, scale factors) of
#: PLACE_LOCAL: the full-resolution stage's cells match only an estimate turned and scaled about right.
PLACE_TOP = 4
PLACE_LOCAL = (((-15.0, -7.5, 0.0, 7.5, 15.0), (0.88, 1.0, 1.13)),
               ((-3.75, 0.0, 3.75), (0.94, 1.0, 1.06)))


def _spectra(img: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The FFTs at ``shape`` of ``img``'s support, ``img`` and its square: :func:`masked_ncc`'s image side."""
    return tuple(np.fft.rfft2(a, shape) for a in (np.ones_like(img), img, img * img))


def masked_ncc(img: np.ndarray, tpl: np.ndarray, tpl_mask: np.ndarray, min_pixels: float, *, shape=None,
               spectra=None) -> np.ndarray:
    """The NCC of ``tpl`` (``(h, w)`` float, valid where ``tpl_mask`` is 1) at every offset on ``img``
    (``(H, W)`` float), over the pixels both hold (Padfield's masked NCC, by FFT); -1 where fewer than
    ``min_pixels`` overlap or either side is flat. ``shape``: the FFTs' size, at least
    ``(H + h - 1, W + w - 1)`` (None: that); ``spectra``: :func:`_spectra` of ``img`` at it.

    Returns ``shape``: entry ``(i, j)`` puts the template's pixel ``(x, y)`` on the image's
    ``(x + j - (w - 1), y + i - (h - 1))``.
    """
    if shape is None:
        shape = (img.shape[0] + tpl.shape[0] - 1, img.shape[1] + tpl.shape[1] - 1)
    f1, fi, fi2 = _spectra(img, shape) if spectra is None else spectra
    m, t = tpl_mask[::-1, ::-1], (tpl * tpl_mask)[::-1, ::-1]
    fm, ft, ft2 = (np.fft.rfft2(a, shape) for a in (m, t, t * t))
    n, s_i, s_i2, s_t, s_t2, s_it = (np.fft.irfft2(x * y, shape)
                                     for x, y in ((f1, fm), (fi, fm), (fi2, fm), (f1, ft), (f1, ft2), (fi, ft)))
    n = np.round(n)
    n_safe = np.maximum(n, 1.0)
    var = np.maximum(s_i2 - s_i * s_i / n_safe, 0.0) * np.maximum(s_t2 - s_t * s_t / n_safe, 0.0)
    num = s_it - s_i * s_t / n_safe
    ok = (n >= min_pixels) & (var > 1e-12 * n_safe * n_safe)
    return np.where(ok, num / np.sqrt(np.where(ok, var, 1.0)), -1.0)


def _gradient(g: np.ndarray) -> np.ndarray:
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(gx * gx + gy * gy).astype(np.float64)


def placements(detail: np.ndarray, wide: np.ndarray, *, side: int = PLACE_SIDE, scales=PLACE_SCALES,
               angles=PLACE_ANGLES, min_overlap: float = PLACE_MIN_OVERLAP) -> list[tuple[float, np.ndarray]]:
    """``(ncc, wide_H_detail)`` for every scale of ``scales`` and turn of ``angles``: the similarity
    that puts ``detail`` (``(h, w)`` float gray), shrunk by the scale and turned, where its gradient
    magnitude best correlates with ``wide``'s (both at ``wide``'s working copy of long side ``side``),
    in the images' own pixels; best first (ties: the earlier scale and turn)."""
    f = min(1.0, side / max(wide.shape))
    w_small = cv2.resize(wide, scaled(wide, f), interpolation=cv2.INTER_AREA) if f < 1 else wide
    target = _gradient(w_small)
    dh, dw = detail.shape
    # one FFT size for every scale and turn (the largest turned copy's), the target's FFTs made once
    reach = int(np.ceil(np.hypot(dw, dh) * max(scales) * f)) + 2
    shape = (cv2.getOptimalDFTSize(target.shape[0] + reach), cv2.getOptimalDFTSize(target.shape[1] + reach))
    spectra = _spectra(target, shape)
    out = []
    for scale in scales:
        size = (max(8, round(dw * scale * f)), max(8, round(dh * scale * f)))
        d_small = cv2.resize(detail, size, interpolation=cv2.INTER_AREA)
        # the detail's pixels -> its small copy's, measured so that the copy's rounding is exact
        to_small = np.diag([size[0] / dw, size[1] / dh, 1.0])
        for angle in angles:
            centre = ((size[0] - 1) / 2, (size[1] - 1) / 2)
            R = cv2.getRotationMatrix2D(centre, float(angle), 1.0)
            c, s = abs(R[0, 0]), abs(R[0, 1])
            cw, ch = int(np.ceil(size[0] * c + size[1] * s)), int(np.ceil(size[0] * s + size[1] * c))
            R[0, 2] += (cw - 1) / 2 - centre[0]
            R[1, 2] += (ch - 1) / 2 - centre[1]
            turned = cv2.warpAffine(d_small, R, (cw, ch), flags=cv2.INTER_LINEAR)
            # the border pixels mix in the canvas's zeros: not counted
            mask = cv2.erode(cv2.warpAffine(np.ones_like(d_small), R, (cw, ch), flags=cv2.INTER_NEAREST),
                             np.ones((3, 3), np.uint8)).astype(np.float64)
            r = masked_ncc(target, _gradient(turned) * mask, mask, min_overlap * mask.sum(), shape=shape,
                           spectra=spectra)
            i, j = np.unravel_index(int(np.argmax(r)), r.shape)  # argmax: the first of equals
            shift = np.array([[1.0, 0.0, j - (cw - 1)], [0.0, 1.0, i - (ch - 1)], [0.0, 0.0, 1.0]])
            from_small = np.diag([wide.shape[1] / w_small.shape[1], wide.shape[0] / w_small.shape[0], 1.0])
            H = from_small @ shift @ np.vstack([R, [0.0, 0.0, 1.0]]) @ to_small
            out.append((float(r[i, j]), H))
    order = sorted(range(len(out)), key=lambda k: -out[k][0])
    return [out[k] for k in order]


def refine_placement(detail: np.ndarray, wide: np.ndarray, wide_H_detail: np.ndarray) -> tuple[float, np.ndarray]:
    """``(ncc, wide_H_detail)``: :func:`placements` again around the similarity ``wide_H_detail``'s
    scale and turn, in the steps of :data:`PLACE_LOCAL`, each round from the last one's best."""
    H, best = wide_H_detail, -np.inf
    for turns, factors in PLACE_LOCAL:
        scale = float(np.hypot(H[0, 0], H[1, 0]))
        angle = float(np.degrees(np.arctan2(-H[1, 0], H[0, 0])))  # y down: counter-clockwise on screen
        best, H = placements(detail, wide, scales=[scale * k for k in factors],
                             angles=[angle + d for d in turns])[0]
    return best, H


def placement_starts(prep: PreparedPair, top: int = PLACE_TOP) -> list[tuple[str, np.ndarray]]:
    """``(name, tgt_H_src)`` of the ``top`` best :func:`placements` each way, the source as a detail
    of the target (``placed-src1``, ...) and the target as a detail of the source (``placed-tgt1``,
    ...), on the images' gray copies at their own size, each refined (:func:`refine_placement`);
    highest refined correlation first (ties: the source as the detail first)."""
    src, tgt = prep.gray(None)
    out = []
    for way, detail, wide in (("src", src, tgt), ("tgt", tgt, src)):
        for k, (_, H) in enumerate(placements(detail, wide)[:top]):
            r, H = refine_placement(detail, wide, H)
            H = H if way == "src" else np.linalg.inv(H)
            out.append((r, f"placed-{way}{k + 1}", H / H[2, 2]))
    out.sort(key=lambda o: -o[0])  # stable
    return [(name, H) for _, name, H in out]
