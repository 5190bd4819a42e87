"""The mosaic's pixels: every image warped into the mosaic frame, exposure-compensated, cut along
seams and blended, with OpenCV's ``detail`` module (the steps of ``cv2.Stitcher``'s compositing).

* Gain compensation (``BlocksGainCompensator``) and seam finding (``GraphCutSeamFinder``, colour
  cost) run on copies at a reduced scale (about :data:`SEAM_PIXELS` per image).
* The final warp is at full size, one image at a time, fed to a ``MultiBandBlender`` (or a
  ``FeatherBlender``, or no blending): memory holds the blender's mosaic plus one warped image.

Frames: ``mosaic_H_k`` (3, 3) maps image ``k``'s pixels to the mosaic's pixels (pixel centres at
integer coordinates), the mosaic ``(W, H)`` starting at pixel (0, 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from .. import geometry as geo
from ..errors import InputError

__all__ = ["BLENDS", "MAX_MOSAIC_PIXELS", "SEAM_PIXELS", "composite", "mosaic_frame"]

BLENDS = ("multiband", "feather", "none")
#: Pixels per image at the scale where exposure and seams are estimated (cv2.Stitcher's 0.1 MP).
SEAM_PIXELS = 100_000
#: A mosaic larger than this is refused (an adjustment that ran away, or far too many images).
MAX_MOSAIC_PIXELS = 400_000_000


def _quad(H, wh) -> np.ndarray:
    return geo.project(np.asarray(H, np.float64), geo.image_corners(wh[1], wh[0]))


def mosaic_frame(ref_H: dict[int, np.ndarray], whs: dict[int, tuple[int, int]]):
    """The translation that puts every image at non-negative mosaic pixels, and the mosaic's size.

    Returns ``({k: mosaic_H_k}, (W, H))``. Raises InputError for a mosaic over
    :data:`MAX_MOSAIC_PIXELS` or an image that the homographies fold.
    """
    for k, H in ref_H.items():
        if not geo.is_proper(H, whs[k]):
            raise InputError("the adjusted homographies fold an image", hint=f"image {k}")
    pts = np.concatenate([_quad(H, whs[k]) for k, H in ref_H.items()])
    x0, y0 = np.floor(pts.min(0))
    x1, y1 = np.ceil(pts.max(0))
    W, H = int(x1 - x0) + 1, int(y1 - y0) + 1
    if W * H > MAX_MOSAIC_PIXELS:
        raise InputError(f"the mosaic would be {W}x{H} pixels", hint=f"at most {MAX_MOSAIC_PIXELS:,} pixels")
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    return {k: geo.compose(T, H) for k, H in ref_H.items()}, (W, H)


def _warp(img: np.ndarray, H: np.ndarray, full_wh, scale: float):
    """``img`` (image ``full_wh`` read at ``scale``) warped by ``mosaic_H`` (full-size pixels) at that
    scale into its own bounding box: ``(warped (h, w, 3) uint8, mask (h, w) uint8, (x, y) of the box)``."""
    wh_small = (img.shape[1], img.shape[0])
    # the small copy's pixel -> the image's -> the mosaic's -> the mosaic's at this scale
    M = geo.normalize(np.diag([scale, scale, 1.0]) @ H @ geo.frame_scale(wh_small, full_wh))
    q = _quad(M, wh_small)
    x0, y0 = np.floor(q.min(0)).astype(int)
    x1, y1 = np.ceil(q.max(0)).astype(int)
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    size = (int(x1 - x0) + 1, int(y1 - y0) + 1)
    warped = cv2.warpPerspective(img, T @ M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    mask = cv2.warpPerspective(np.full(img.shape[:2], 255, np.uint8), T @ M, size, flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return warped, mask, (int(x0), int(y0))


def composite(read: Callable[[int, float], np.ndarray], mosaic_H: dict[int, np.ndarray],
              whs: dict[int, tuple[int, int]], size: tuple[int, int], *, blend: str = "multiband",
              compensate: bool = True, progress: Callable[[str], None] | None = None) -> np.ndarray:
    """The mosaic ``(H, W, 3)`` uint8 (black where no image is).

    Args:
        read: ``read(k, scale)`` -> image ``k`` as ``(h, w, 3)`` uint8 at ``scale`` of its size
            (``round(w * scale)`` wide, at least 1 px).
        mosaic_H: ``{k: mosaic_H_k}`` (:func:`mosaic_frame`); whs: ``{k: (w, h)}``; size: ``(W, H)``.
        blend: one of :data:`BLENDS`; compensate: gain compensation.
    """
    if blend not in BLENDS:
        raise ValueError(f"blend must be one of {BLENDS}")
    keys = sorted(mosaic_H)
    area = float(np.median([whs[k][0] * whs[k][1] for k in keys]))
    seam_scale = min(1.0, math.sqrt(SEAM_PIXELS / area))
    small = {k: _warp(read(k, seam_scale), mosaic_H[k], whs[k], seam_scale) for k in keys}
    corners = [small[k][2] for k in keys]
    imgs = [small[k][0] for k in keys]
    masks = [small[k][1] for k in keys]
    comp = None
    if compensate and len(keys) > 1:
        if progress:
            progress("exposure")
        comp = cv2.detail.ExposureCompensator_createDefault(cv2.detail.ExposureCompensator_GAIN_BLOCKS)
        comp.feed(corners=corners, images=imgs, masks=masks)
    seams = masks
    if blend != "none" and len(keys) > 1:
        if progress:
            progress("seams")
        finder = cv2.detail_GraphCutSeamFinder("COST_COLOR")
        found = finder.find([i.astype(np.float32) for i in imgs], corners, [cv2.UMat(m) for m in masks])
        seams = [m.get() if isinstance(m, cv2.UMat) else m for m in found]
    del small, imgs
    W, H = size
    if blend == "multiband":
        blender = cv2.detail_MultiBandBlender()
        width = math.sqrt(W * H) * 0.05  # cv2.Stitcher's blend strength, 5 %
        blender.setNumBands(max(1, int(math.ceil(math.log(max(width, 2)) / math.log(2)) - 1)))
    elif blend == "feather":
        blender = cv2.detail_FeatherBlender()
        blender.setSharpness(1.0 / max(1.0, math.sqrt(W * H) * 0.05))
    else:
        blender = cv2.detail.Blender_createDefault(cv2.detail.Blender_NO)
    blender.prepare((0, 0, W, H))
    for n, k in enumerate(keys):
        if progress:
            progress(f"warping image {n + 1}/{len(keys)}")
        warped, mask, tl = _warp(read(k, 1.0), mosaic_H[k], whs[k], 1.0)
        if comp is not None:
            warped = comp.apply(n, tl, warped, mask)
        seam = cv2.dilate(seams[n], None)
        seam = cv2.resize(seam, (mask.shape[1], mask.shape[0]), interpolation=cv2.INTER_LINEAR_EXACT)
        mask = cv2.bitwise_and(seam, mask)
        blender.feed(warped.astype(np.int16), mask, tl)
        del warped
    out, out_mask = blender.blend(None, None)
    out = np.clip(out, 0, 255).astype(np.uint8)
    out[out_mask == 0] = 0
    return out
