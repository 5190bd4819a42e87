"""Wide-baseline test pairs: two views of one planar scene from far-apart viewpoints, the ``wide``
protocol of ``ihn compare``.

The scene is a photo on a plane; beyond the photo's edges the plane goes on as its mirror image
(OpenCV's ``BORDER_REFLECT``), so the truth holds on every pixel of both views. Both images are
:data:`CROP` (2/3) of the photo's width and height, as in the fullres protocol. In the plane's
pixels (the photo's), with ``c`` an image's centre:

* the **target** looks straight at the plane: ``photo_H_tgt = T(p_t) S(a_t) T(-c)``, ``a_t`` photo
  pixels per target pixel;
* the **source**'s camera differs from the target's by
  - a **rotation** about its axis, uniform in [-180, 180] degrees;
  - a **zoom** ``z`` log-uniform in [1/3, 3]: a length of the scene is ``z`` times as long in the
    source as in the target (``a_s = a_t / z``);
  - a **tilt**: the camera turned by an angle uniform in [0, 60] degrees from the plane's normal,
    about an axis of uniform direction, with a focal length of :data:`FOCAL` (2) times the image's
    long side (about 28 degrees across): the scene foreshortened by ``cos(tilt)`` at the centre
    (ASIFT's tilt ``1 / cos``, up to 2) and more towards the far side;
  - a **shift** of the view: the source's centre is the target point at 25-60 % (:data:`SHIFT`) of
    the target's width (x) and height (y) from its centre, in a uniform direction (a pure shift moves
    every corner by that much);
* the view that sees less of the scene shows it at 0.6-1 photo pixels per image pixel (at most
  1.7 times the photo's own detail), the other at ``z`` (or ``1 / z``) times that; the target's
  place on the photo is drawn where both views fit;
* **solvable**: the geometry is drawn again until the overlap covers at least 30 % of one image and
  5 % of the other (:data:`MIN_OVERLAP`), and at least half of each image shows the photo itself,
  not its mirror image (:data:`MIN_INSIDE`): the extremes of zoom, tilt and shift rarely coincide;
* each view is rendered from the photo shrunk (area average) to its least compressed scale, so
  that zoomed-out views are not aliased; then, on each side independently, the fullres protocol's
  lighting, gamma, blur, sensor noise and JPEG (:mod:`ihn_cli.evaluate.fullres_protocol`).

The ground truth ``tgt_H_src = inv(photo_H_tgt) photo_H_src`` maps a source pixel to the target
pixel showing the same point (pixel centres at integer coordinates). The **error** of an answer is
the mean distance, in target pixels, between where it and the truth send the points of a grid over
the overlap (:func:`overlap_points`), not the source's corners: with a zoom of 3 or a strong tilt
the corners land far outside the target, and an error there measures extrapolation rather than the
part that both images show.

Every pair is a pure function of ``(seed, photo index, pair index)``: the same set on every machine.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .. import geometry as geo
from .fullres_protocol import CROP, _camera, _lighting

__all__ = ["ROTATION", "ZOOM", "TILT", "SHIFT", "FOCAL", "MIN_OVERLAP", "MIN_INSIDE", "GRID",
           "make_wide_pair", "wide_pairs", "wide_pairs_of_size", "overlap_points", "overlap_shares"]

#: Rotation about the camera's axis, degrees either way.
ROTATION = 180.0
#: Zoom range (source scale / target scale), log-uniform.
ZOOM = (1.0 / 3.0, 3.0)
#: The camera's tilt from the plane's normal, degrees.
TILT = (0.0, 60.0)
#: The view's shift: the source centre's distance from the target's, a share of the target's size.
SHIFT = (0.25, 0.60)
#: Focal length of the tilted camera, in multiples of the image's long side.
FOCAL = 2.0
#: The overlap's least share of (one image, the other image).
MIN_OVERLAP = (0.30, 0.05)
#: The least share of each image that shows the photo itself (the rest: its mirror image).
MIN_INSIDE = 0.5
#: Photo pixels per image pixel of the view that sees less of the scene.
DETAIL = (0.6, 1.0)
#: Points per side of the grid over the overlap's bounding box (those inside the overlap are kept).
GRID = 16
_TRIES = 2000
_PROBE = 24  # points per side of the grids that measure the shares


def _T(x, y):
    return np.array([[1, 0, x], [0, 1, y], [0, 0, 1]], np.float64)


def _S(s):
    return np.diag([s, s, 1.0])


def _R(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float64)


def _tilt(deg, axis_deg, focal):
    """The plane (centred, in pixels of the view at its centre) -> the view's centred pixels, for a
    camera turned by ``deg`` about an axis at ``axis_deg``: ``(x, y) -> (x cos t, y) / (1 + x sin t / f)``
    in the axis' frame, so foreshortened by ``cos t`` at the centre, its horizon ``f cot t`` away."""
    t = math.radians(deg)
    G = np.array([[math.cos(t), 0, 0], [0, 1, 0], [math.sin(t) / focal, 0, 1]], np.float64)
    return _R(axis_deg) @ G @ _R(-axis_deg)


def _grid(w, h, n):
    xs, ys = np.linspace(0, w - 1, n), np.linspace(0, h - 1, n)
    return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)


def _inside(pts, w, h):
    return (pts[:, 0] >= -0.5) & (pts[:, 0] <= w - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] <= h - 0.5)


def _project_front(H, pts):
    """``pts`` ``(N, 2)`` mapped by ``H``, and whether each lands in front (``w > 0``)."""
    ph = np.c_[pts, np.ones(len(pts))] @ H.T
    front = ph[:, 2] > 1e-12
    with np.errstate(all="ignore"):
        out = ph[:, :2] / ph[:, 2:3]
    return out, front


def overlap_shares(tgt_H_src, wh) -> tuple[float, float]:
    """``(share of the target, share of the source)`` that the other image shows: grids of
    ``24 x 24`` pixels of each, mapped by the truth, counted inside the other (both ``wh = (w, h)``).
    ``tgt_H_src`` must map the whole source in front (w > 0), as the generator's truths do."""
    w, h = wh
    H = geo.normalize(np.asarray(tgt_H_src, np.float64))  # w = 1 at the source's origin: > 0 on it all
    g = _grid(w, h, _PROBE)
    in_t, front = _project_front(H, g)
    share_s = float(np.mean(front & _inside(in_t, w, h)))
    in_s, front = _project_front(np.linalg.inv(H), g)
    share_t = float(np.mean(front & _inside(in_s, w, h)))
    return share_t, share_s


def overlap_points(tgt_H_src, wh, n: int = GRID) -> np.ndarray:
    """The source pixels the error is measured at: the points of an ``n x n`` grid over the bounding
    box of the overlap in the target (the source's outline mapped by the truth, clipped to the
    target) that lie inside it, mapped back to the source by the truth. ``(K, 2)`` float64, K >= 1."""
    w, h = wh
    H = np.asarray(tgt_H_src, np.float64)
    quad = geo.project(H, geo.image_corners(h, w)).astype(np.float32)
    rect = geo.image_corners(h, w).astype(np.float32)
    area, poly = cv2.intersectConvexConvex(quad, rect)
    if poly is None or area <= 0:
        raise ValueError("the two images do not overlap")
    poly = poly.reshape(-1, 2).astype(np.float64)
    (x0, y0), (x1, y1) = poly.min(0), poly.max(0)
    xs, ys = np.linspace(x0, x1, n + 2)[1:-1], np.linspace(y0, y1, n + 2)[1:-1]
    pts = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    keep = [cv2.pointPolygonTest(poly.astype(np.float32), (float(x), float(y)), False) >= 0 for x, y in pts]
    pts = pts[np.asarray(keep, bool)]
    if len(pts) == 0:
        pts = poly.mean(0, keepdims=True)
    return geo.project(np.linalg.inv(H), pts)


def _geometry(photo_wh, wh, rng: np.random.Generator):
    """``(photo_H_src, photo_H_tgt, view)`` of one drawing that meets the solvability rules, drawn
    again (from the same generator) until one does; ``view``: its parameters (JSON-able)."""
    W, H = photo_wh
    w, h = wh
    c = _T(-(w - 1) / 2.0, -(h - 1) / 2.0)
    c_inv = np.linalg.inv(c)
    g = _grid(w, h, _PROBE)
    for _ in range(_TRIES):
        rot = rng.uniform(-ROTATION, ROTATION)
        zoom = math.exp(rng.uniform(math.log(ZOOM[0]), math.log(ZOOM[1])))
        tilt, axis = rng.uniform(*TILT), rng.uniform(0.0, 180.0)
        shift, direction = rng.uniform(*SHIFT), rng.uniform(0.0, 2 * math.pi)
        detail = rng.uniform(*DETAIL)
        a_t, a_s = (detail * zoom, detail) if zoom >= 1 else (detail, detail / zoom)
        # Both views about a target centred at the photo's origin, then the target's place drawn.
        tgt = _S(a_t) @ c
        p_s = a_t * np.array([shift * w * math.cos(direction), shift * h * math.sin(direction)])
        src_H_photo = c_inv @ _R(rot) @ _tilt(tilt, axis, FOCAL * max(w, h)) @ _S(1.0 / a_s) @ _T(-p_s[0], -p_s[1])
        src = np.linalg.inv(src_H_photo)
        corners = np.r_[geo.project(tgt, geo.image_corners(h, w)), geo.project(src, geo.image_corners(h, w))]
        lo, hi = corners.min(0), corners.max(0)
        place = []
        for k, side in enumerate((W, H)):
            a, b = -0.5 - lo[k], side - 0.5 - hi[k]
            place.append(rng.uniform(a, b) if a <= b else (a + b) / 2.0)
        tgt, src = _T(*place) @ tgt, _T(*place) @ src
        if not geo.is_proper(src, (w, h)):
            continue
        if min(np.mean(_inside(geo.project(v, g), W, H)) for v in (tgt, src)) < MIN_INSIDE:
            continue
        share_t, share_s = overlap_shares(np.linalg.inv(tgt) @ src, wh)
        if max(share_t, share_s) >= MIN_OVERLAP[0] and min(share_t, share_s) >= MIN_OVERLAP[1]:
            view = {"rotation_deg": rot, "zoom": zoom, "tilt_deg": tilt, "shift": shift,
                    "overlap_of_target": share_t, "overlap_of_source": share_s}
            return src, tgt, {k: round(float(v), 3) for k, v in view.items()}
    raise RuntimeError(f"no solvable wide pair in {_TRIES} draws for a {W}x{H} photo")


def _render(photo: np.ndarray, photo_H_view: np.ndarray, wh) -> np.ndarray:
    """The view ``photo_H_view`` of ``photo`` (``(H, W, 3)`` uint8) at ``wh``: the photo first shrunk
    (area average) to the view's least compressed scale at its centre when that is below 1."""
    w, h = wh
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    eps = 0.5
    pts = geo.project(photo_H_view, np.array([centre, centre + [eps, 0], centre + [0, eps]]))
    J = np.stack([pts[1] - pts[0], pts[2] - pts[0]], 1) / eps
    k = float(np.linalg.svd(J, compute_uv=False)[-1])  # photo pixels per view pixel, least compressed
    src, M = photo, photo_H_view
    if k > 1.0:
        H0, W0 = photo.shape[:2]
        small = (max(1, round(W0 / k)), max(1, round(H0 / k)))
        src = cv2.resize(photo, small, interpolation=cv2.INTER_AREA)
        M = geo.frame_scale((W0, H0), small) @ photo_H_view
    return cv2.warpPerspective(src, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REFLECT)


def make_wide_pair(photo: np.ndarray, rng: np.random.Generator):
    """One wide-baseline pair from ``photo`` (``(H, W, 3)`` uint8 RGB).

    Returns ``(src, tgt, tgt_H_src, points, view)``: two ``(h, w, 3)`` uint8 RGB images of
    :data:`CROP` times the photo's size, the ``(3, 3)`` float64 ground truth in their pixels, the
    ``(K, 2)`` source pixels the error is measured at (:func:`overlap_points`), and the view's
    parameters: ``{"rotation_deg", "zoom", "tilt_deg", "shift", "overlap_of_target", "overlap_of_source"}``.
    """
    Hp, Wp = photo.shape[:2]
    wh = (round(Wp * CROP), round(Hp * CROP))
    photo_H_src, photo_H_tgt, view = _geometry((Wp, Hp), wh, rng)
    tgt_H_src = geo.normalize(np.linalg.inv(photo_H_tgt) @ photo_H_src)
    src, tgt = _render(photo, photo_H_src, wh), _render(photo, photo_H_tgt, wh)
    src, tgt = _camera(_lighting(src, rng), rng), _camera(_lighting(tgt, rng), rng)
    return np.ascontiguousarray(src), np.ascontiguousarray(tgt), tgt_H_src, overlap_points(tgt_H_src, wh), view


def wide_pairs(photos: list[np.ndarray], n_pairs: int, seed: int):
    """``n_pairs`` pairs, cycling through ``photos`` (RGB uint8 at their own sizes) in a seeded order
    (as :func:`ihn_cli.evaluate.fullres_protocol.fullres_pairs`).

    Returns ``(src list, tgt list, H_gt (N, 3, 3), names, points list, views)``: ``views`` one dict of
    :func:`make_wide_pair`'s parameters per pair, with its ``"name"``.
    """
    if not photos:
        raise ValueError("no photos")
    srcs, tgts, Hs, names, points, views = [], [], [], [], [], []
    order = np.random.default_rng([seed, len(photos)]).permutation(len(photos))
    for k in range(int(n_pairs)):
        i, j = int(order[k % len(photos)]), k // len(photos)
        s, t, H, p, view = make_wide_pair(photos[i], np.random.default_rng([seed, i, j]))
        name = f"photo {i} pair {j}"
        srcs.append(s), tgts.append(t), Hs.append(H), names.append(name), points.append(p)
        views.append({"name": name, **view})
    return srcs, tgts, np.stack(Hs), names, points, views


def wide_pairs_of_size(photos: list[np.ndarray], n_pairs: int, seed: int, wh) -> tuple:
    """As :func:`wide_pairs`, every photo first resized (bicubic) so that the pairs are about
    ``wh = (w, h)`` px (as :func:`ihn_cli.evaluate.fullres_protocol.pairs_of_size`): for timing."""
    size = (max(1, round(int(wh[0]) / CROP)), max(1, round(int(wh[1]) / CROP)))
    return wide_pairs([cv2.resize(p, size, interpolation=cv2.INTER_CUBIC) for p in photos], n_pairs, seed)
