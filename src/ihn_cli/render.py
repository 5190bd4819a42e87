"""Warping and visualisation of an alignment (numpy + OpenCV; no torch).

Conventions are those of :mod:`ihn_cli.geometry`: ``tgt_H_src`` maps a source pixel
``(x, y, 1)`` to the target pixel it shows, pixel centres at integer coordinates, sizes as
``(w, h)``, images as ``(H, W[, C])`` arrays in RGB(A) order.
"""

from __future__ import annotations

import re

import cv2
import numpy as np

from . import geometry as geo
from .errors import InputError, MatrixError
from .imageio import to_uint8_rgb
from .limits import MAX_OUTPUT_SIDE, MAX_PIXELS

__all__ = ["warp_image", "render_overlay", "render_mask", "parse_size", "size_problem", "check_homography", "OUTLINE_COLOR", "OVERLAY_STYLES"]

#: Colour of the projected source outline (RGB); drawn over a dark edge so it shows on any image.
OUTLINE_COLOR = (255, 255, 0)

# OpenCV's remap limits destination sizes to below SHRT_MAX; the pixels written, to the inputs' limit.
_MAX_SIDE = MAX_OUTPUT_SIDE

_SIZE_RE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def check_homography(H) -> np.ndarray:
    """``H`` as a float64 ``(3, 3)`` array, or :class:`MatrixError` when it cannot be warped with:
    a wrong shape, non-finite entries, or singular or ill-conditioned (:func:`ihn_cli.geometry.homography_defect`).

    Accepts anything ``np.asarray`` takes (lists, numpy, CPU torch tensors).
    A matrix with entries far from 1 (beyond 1e8 or 1e-8) comes back scaled by a power of two.
    """
    try:
        a = np.asarray(H, dtype=np.float64)
    except (TypeError, ValueError):
        raise MatrixError("homography must be a 3x3 array of numbers") from None
    defect = geo.homography_defect(a)
    if defect == "shape":
        raise MatrixError(f"homography must be 3x3, got shape {a.shape}")
    if defect is not None:
        raise MatrixError(f"homography {geo.DEFECTS[defect]}")
    peak = np.abs(a).max()
    if not 1e-8 <= peak <= 1e8:
        # Scaled by a power of two (exact) to entries near 1: the same homography, which OpenCV
        # could not use with entries of 1e300.
        a = np.ldexp(a, -np.frexp(peak)[1])
    return a


def _check_wh(out_wh) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in out_wh)
    except (TypeError, ValueError):
        raise InputError(f"output size must be (w, h), got {out_wh!r}") from None
    problem = size_problem(w, h)
    if problem:
        raise InputError(f"output size {w}x{h} out of range: {problem}")
    return w, h


def size_problem(w: int, h: int) -> str | None:
    """Why ``w x h`` cannot be an output size (each side 1..:data:`~ihn_cli.limits.MAX_OUTPUT_SIDE`,
    at most :data:`~ihn_cli.limits.MAX_PIXELS` pixels in all, as for an image read), or None."""
    if w <= 0 or h <= 0:
        return "width and height must be positive"
    if w > _MAX_SIDE or h > _MAX_SIDE:
        return f"each side must be at most {_MAX_SIDE}"
    if w * h > MAX_PIXELS:
        return f"{w * h} pixels, more than the limit of {MAX_PIXELS}"
    return None


def warp_image(src_img, tgt_H_src, out_wh, *, border_value=0) -> np.ndarray:
    """The source image seen in the target's frame: ``out(x) = src(H^-1 x)``.

    A source pixel at ``p`` lands at ``H p`` in the output (bilinear interpolation; pixels
    that come from outside the source get ``border_value``).

    Args:
        src_img: ``(h, w)`` or ``(h, w, C)`` with ``C <= 4``; uint8, uint16, int16, float32 or float64.
        tgt_H_src: ``(3, 3)`` homography from source pixels to target pixels.
        out_wh: ``(w, h)`` of the output (normally the target's size).
        border_value: the fill value (a number, or one per channel).
    Returns:
        ``(h_out, w_out[, C])`` with the source's dtype and channels (channel order untouched).
    Raises:
        MatrixError: ``H`` is not 3x3, not finite or singular.
        InputError: a bad image or output size.
    """
    H = check_homography(tgt_H_src)
    w, h = _check_wh(out_wh)
    src = np.asarray(src_img)
    if not (src.ndim == 2 or (src.ndim == 3 and 1 <= src.shape[2] <= 4)) or src.size == 0:
        raise InputError(f"image to warp must be HxW or HxWxC with C <= 4, got shape {src.shape}")
    if src.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        raise InputError(f"cannot warp an image of dtype {src.dtype} (use uint8, uint16 or float32)")
    if np.isscalar(border_value):
        border = (float(border_value),) * 4
    else:
        border = tuple(float(v) for v in border_value) + (0.0,) * (4 - len(border_value))
    out = cv2.warpPerspective(
        np.ascontiguousarray(src), H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border
    )
    if src.ndim == 3 and out.ndim == 2:  # OpenCV drops a single channel axis
        out = out[:, :, None]
    return out


def _project(H: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(N, 2)`` through ``H``: ``(N, 2)`` projections and the ``(N,)`` homogeneous w."""
    ph = np.c_[pts, np.ones(len(pts))] @ H.T
    w = ph[:, 2]
    safe = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return ph[:, :2] / safe[:, None], w


#: The styles of :func:`render_overlay`; the first is the default.
OVERLAY_STYLES = ("falsecolor", "checker", "blend")


def render_overlay(src_img, tgt_img, tgt_H_src, *, style: str = "falsecolor", alpha: float = 0.5,
                   tile: int | None = None) -> np.ndarray:
    """A picture of the alignment: the warped source and the target together, plus the source's outline.

    Args:
        src_img, tgt_img: images (any layout :func:`~ihn_cli.imageio.to_uint8_rgb` takes).
        tgt_H_src: ``(3, 3)`` homography from source pixels to target pixels.
        style: ``"falsecolor"``: the target's gray in red and blue, the warped source's gray in
            green, so that where the two agree the picture is gray and where they differ it is
            green (the source brighter) or magenta (the target brighter): a misalignment shows
            as coloured fringes along every edge, wider the larger it is. Outside the warped
            source the target shows in gray. ``"checker"``: tiles taken alternately from the
            target and the warped source, in colour; edges break at the tile borders where the
            two disagree. ``"blend"``: ``(1 - alpha) * target + alpha * warped source``.
        alpha: weight of the warped source in ``"blend"`` (0 = target only).
        tile: side of the ``"checker"`` tiles in target pixels; default an eighth of the
            target's shorter side (at least 4).
    Returns:
        ``(H_t, W_t, 3)`` uint8 RGB at the target's size, with the quadrilateral of the 4
        projected source corners drawn in :data:`OUTLINE_COLOR` (line width grows with the
        image size); the outline is left out when a corner projects behind the camera.
    Raises:
        MatrixError: bad ``H``; InputError: bad images, ``style``, ``alpha`` or ``tile``.
    """
    if style not in OVERLAY_STYLES:
        raise InputError(f"unknown overlay style '{style}' (expected one of: {', '.join(OVERLAY_STYLES)})")
    if not (0.0 <= float(alpha) <= 1.0):
        raise InputError(f"overlay alpha must be in [0, 1], got {alpha}")
    if tile is not None and int(tile) < 1:
        raise InputError(f"checker tile must be at least 1 px, got {tile}")
    H = check_homography(tgt_H_src)
    src = to_uint8_rgb(src_img)
    tgt = to_uint8_rgb(tgt_img)
    th, tw = tgt.shape[:2]
    sh, sw = src.shape[:2]

    warped = warp_image(src, H, (tw, th)).astype(np.float32)
    # Coverage of the warped source, soft at its edges (bilinear on a ones image).
    valid = warp_image(np.ones((sh, sw), np.float32), H, (tw, th))[:, :, None]
    t = tgt.astype(np.float32)

    if style == "blend":
        a = float(alpha) * valid
        out = t * (1.0 - a) + warped * a
    elif style == "checker":
        side = int(tile) if tile is not None else max(4, min(tw, th) // 8)
        ys, xs = np.mgrid[0:th, 0:tw]
        from_src = (((ys // side) + (xs // side)) % 2 == 1)[:, :, None] * valid
        out = t * (1.0 - from_src) + warped * from_src
    else:
        gray_t = t @ np.array([0.299, 0.587, 0.114], np.float32)
        gray_s = warped @ np.array([0.299, 0.587, 0.114], np.float32)
        v = valid[:, :, 0]
        green = gray_s * v + gray_t * (1.0 - v)
        out = np.stack([gray_t, green, gray_t], axis=2)
    out = np.ascontiguousarray(np.clip(np.round(out), 0, 255).astype(np.uint8))

    corners = np.array([[0, 0], [sw - 1, 0], [sw - 1, sh - 1], [0, sh - 1]], np.float64)
    proj, _ = _project(H, corners)
    if geo.homography_defect(H, (sw, sh)) != "horizon":  # the outline is a closed quadrilateral
        thickness = max(2, int(round(max(tw, th) / 250)))
        shift = 4  # sub-pixel vertices (1/16 px)
        # Keep the fixed-point coordinates inside int32; only far-off corners get clipped.
        pts = np.round(np.clip(proj, -1e6, 1e6) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, (0, 0, 0), thickness + 2, cv2.LINE_AA, shift)
        cv2.polylines(out, [pts], True, OUTLINE_COLOR, thickness, cv2.LINE_AA, shift)
    return out


def render_mask(mask, out_wh) -> np.ndarray:
    """A ``[0, 1]`` float mask ``(h, w)`` (leading size-1 axes allowed, e.g. ``(1, 1, h, w)``)
    resized bilinearly to ``out_wh = (w, h)`` and scaled to a uint8 gray image (x255).

    Values are clipped to ``[0, 1]``; non-finite values count as 0.
    """
    w, h = _check_wh(out_wh)
    m = np.asarray(mask, dtype=np.float32)
    while m.ndim > 2 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 2 or m.size == 0:
        raise InputError(f"mask must be 2-D (h, w), got shape {np.shape(mask)}")
    m = np.clip(np.nan_to_num(m, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
    r = cv2.resize(np.ascontiguousarray(m), (w, h), interpolation=cv2.INTER_LINEAR)
    return np.round(np.clip(r, 0.0, 1.0) * 255.0).astype(np.uint8)


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)`` (``X`` and surrounding spaces allowed).

    Raises:
        InputError: ``invalid size '64x': expected WxH, e.g. 640x480`` for anything else,
            including zero sides.
    """
    m = _SIZE_RE.match(str(text))
    if not m:
        raise InputError(f"invalid size '{text}': expected WxH, e.g. 640x480")
    w, h = int(m.group(1)), int(m.group(2))
    problem = size_problem(w, h)
    if problem:
        raise InputError(f"invalid size '{text}': {problem}")
    return w, h
