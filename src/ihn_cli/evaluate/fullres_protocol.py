"""Full-resolution test pairs that look like real use: the ``fullres`` protocol of ``ihn compare``.

Each pair is cut from one photo at its own resolution (or upscaled by ``upscale``, a second set of
larger images):

* the **target** is a crop of the photo, its pixels untouched: ``2/3`` of the photo's width and
  height, at a random place that leaves room for the motion;
* the **source** is the region whose corners are the crop's corners each moved by up to
  :data:`MOTION` (25 %) of the crop's width (x) and height (y), warped onto a rectangle of the
  crop's size. The ground truth ``tgt_H_src`` maps a source pixel to the target pixel that shows
  the same point of the photo, so it moves the source's corners by up to 25 % (pixel centres at
  integer coordinates, as :mod:`ihn_cli.geometry`); the errors are in the target's pixels;
* on the **source** only, 1-3 people-sized objects (upright ellipses of another photo's pixels,
  20-45 % of the crop's height, soft edges) are pasted: things that moved between the two shots;
* on **each side** independently: lighting (gain 0.6-1.4, offset +-0.1, a linear ramp of +-20 %
  across the image, a colour cast of +-10 %), gamma 0.7-1.4, Gaussian blur (sigma 0-1.2 px),
  sensor noise (sigma 1-6 of 255, plus shot noise), then JPEG at quality 60-90.

Every pair is a pure function of ``(seed, photo index, pair index)``: the same set on every machine.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import geometry as geo

__all__ = ["MOTION", "CROP", "make_fullres_pair", "fullres_pairs", "pairs_of_size"]

#: Corner motion: up to this share of the crop's width (x) and height (y).
MOTION = 0.25
#: The crop's side as a share of the photo's.
CROP = 2.0 / 3.0


def _lighting(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Gain, offset, a linear ramp, a colour cast and gamma: ``(h, w, 3)`` uint8 -> float32 in [0, 1]."""
    h, w = img.shape[:2]
    x = img.astype(np.float32) / 255.0
    x = x ** np.float32(rng.uniform(0.7, 1.4))
    ang = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = ((xx / max(w - 1, 1) - 0.5) * np.cos(ang) + (yy / max(h - 1, 1) - 0.5) * np.sin(ang)) * 2.0
    gain = rng.uniform(0.6, 1.4) * (1.0 + rng.uniform(-0.2, 0.2) * ramp)
    x = x * gain[:, :, None] * rng.uniform(0.9, 1.1, size=3).astype(np.float32) + np.float32(rng.uniform(-0.1, 0.1))
    return np.clip(x, 0.0, 1.0)


def _camera(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Blur, sensor noise (read + shot) and JPEG: float32 [0, 1] -> uint8 RGB."""
    sigma = rng.uniform(0.0, 1.2)
    if sigma > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    read = rng.uniform(1.0, 6.0) / 255.0
    shot = rng.uniform(0.0, 2e-4)  # variance per unit of intensity
    noise = rng.standard_normal(x.shape, dtype=np.float32) * np.sqrt(read ** 2 + shot * np.clip(x, 0, 1))
    u8 = np.clip(np.round((x + noise) * 255.0), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(u8, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(60, 91))])
    assert ok
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _paste_people(img: np.ndarray, donor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """1-3 upright ellipses of ``donor`` (resized to ``img``'s size), 20-45 % of the height, soft edges."""
    h, w = img.shape[:2]
    donor = cv2.resize(donor, (w, h), interpolation=cv2.INTER_AREA)
    out = img.astype(np.float32)
    for _ in range(int(rng.integers(1, 4))):
        ph = max(4, int(rng.uniform(0.20, 0.45) * h))
        pw = max(4, int(ph * rng.uniform(0.3, 0.5)))
        y, x = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
        dy, dx = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
        mask = np.zeros((ph, pw), np.float32)
        cv2.ellipse(mask, (pw // 2, ph // 2), (max(1, pw // 2 - 1), max(1, ph // 2 - 1)), 0, 0, 360, 1.0, -1)
        mask = cv2.GaussianBlur(mask, (0, 0), max(0.8, 0.02 * ph))[:, :, None]
        region = out[y : y + ph, x : x + pw]
        region[:] = region * (1 - mask) + donor[dy : dy + ph, dx : dx + pw].astype(np.float32) * mask
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def make_fullres_pair(photo: np.ndarray, donor: np.ndarray, rng: np.random.Generator):
    """One pair from ``photo`` (``(H, W, 3)`` uint8 RGB) with moving objects cut from ``donor``.

    Returns ``(src, tgt, tgt_H_src)``: two ``(h, w, 3)`` uint8 RGB images of the crop's size and
    the ``(3, 3)`` float64 ground truth in their pixels.
    """
    H, W = photo.shape[:2]
    w, h = int(round(W * CROP)), int(round(H * CROP))
    mx, my = MOTION * w, MOTION * h
    # The crop's top-left corner (integral: the target keeps the photo's pixels), leaving room
    # for the motion where the photo allows it.
    x0 = int(rng.integers(min(int(mx), (W - w) // 2), max(W - w - int(mx), (W - w) // 2) + 1))
    y0 = int(rng.integers(min(int(my), (H - h) // 2), max(H - h - int(my), (H - h) // 2) + 1))
    corners = geo.image_corners(h, w)
    disp = rng.uniform(-1, 1, size=(4, 2)) * [mx, my]
    # The source shows the quadrilateral "target corners + disp" of the photo: its corner c is the
    # photo point that the target shows at c + disp, so tgt_H_src moves the corners by disp.
    photo_H_src = geo.dlt(corners, corners + disp + [x0, y0])
    src = cv2.warpPerspective(photo, photo_H_src, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
    tgt = photo[y0 : y0 + h, x0 : x0 + w]
    tgt_H_src = geo.dlt(corners, corners + disp)
    src = _paste_people(src, donor, rng)
    src, tgt = _camera(_lighting(src, rng), rng), _camera(_lighting(tgt, rng), rng)
    return np.ascontiguousarray(src), np.ascontiguousarray(tgt), geo.normalize(tgt_H_src)


def fullres_pairs(photos: list[np.ndarray], n_pairs: int, seed: int, *, upscale: float = 1.0):
    """``n_pairs`` pairs, cycling through ``photos`` (RGB uint8 at their own sizes) in a seeded order.

    ``upscale``: each photo is first enlarged by this factor (bicubic), a set of larger images.
    Returns ``(src list, tgt list, H_gt (N, 3, 3), names)``.
    """
    if not photos:
        raise ValueError("no photos")
    srcs, tgts, Hs, names = [], [], [], []
    scaled = {}
    # The photos in a seeded order, so that a short run still mixes their sizes.
    order = np.random.default_rng([seed, len(photos)]).permutation(len(photos))
    for k in range(int(n_pairs)):
        i, j = int(order[k % len(photos)]), k // len(photos)
        if i not in scaled:
            p = photos[i]
            scaled[i] = p if upscale == 1.0 else cv2.resize(
                p, (int(round(p.shape[1] * upscale)), int(round(p.shape[0] * upscale))), interpolation=cv2.INTER_CUBIC)
        rng = np.random.default_rng([seed, i, j])
        donor = photos[(i + 1 + j) % len(photos)] if len(photos) > 1 else photos[i][::-1, ::-1]
        s, t, H = make_fullres_pair(scaled[i], donor, rng)
        srcs.append(s), tgts.append(t), Hs.append(H), names.append(f"photo {i} pair {j}")
    return srcs, tgts, np.stack(Hs), names


def pairs_of_size(photos: list[np.ndarray], n_pairs: int, seed: int, wh) -> tuple:
    """As :func:`fullres_pairs`, every photo first resized (bicubic) so that the pairs are about
    ``wh = (w, h)`` px (within a pixel of rounding): pairs of one size, for timing."""
    w, h = int(wh[0]), int(wh[1])
    size = (max(1, round(w / CROP)), max(1, round(h / CROP)))
    return fullres_pairs([cv2.resize(p, size, interpolation=cv2.INTER_CUBIC) for p in photos], n_pairs, seed)
