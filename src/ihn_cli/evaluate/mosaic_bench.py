"""A mosaic benchmark with truth by construction: tiles cut from a photo, stitched back.

Each set (:func:`make_tile_set`) lays a grid of 2x2 to 3x4 tiles over a photo at its own size,
overlapping by 20-50 % (one overlap per set), each tile the photo region under its own
homography (its corners moved by up to :data:`CORNER_JITTER` of the tile's size), with its own
lighting (gain, gamma), blur and JPEG. The truth is every tile's ``photo_H_tile``. A set with a
featureless tile (:func:`textured`) is drawn again.

Error (:func:`mosaic_error`): every tile's corners placed in the mosaic frame by a method, one
best-fit homography of all of them onto their true places in the photo (least squares), and the
mean distance that is left, in the photo's pixels. A method completes a set when it places every
tile. Methods: ``ihn stitch``'s planning (:func:`ihn_cli.stitch.plan`) and OpenCV's ``Stitcher`` in
SCANS and PANORAMA modes (its tiles' corners from its cameras, :func:`opencv_corners`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry as geo

__all__ = [
    "CORNER_JITTER",
    "GRIDS",
    "MIN_PHOTO_SIDE",
    "TileSet",
    "ihn_corners",
    "make_tile_set",
    "mosaic_error",
    "opencv_corners",
    "run_mosaic_bench",
    "textured",
]

#: The grids a set is laid out on (rows, columns): 4 to 12 tiles.
GRIDS = ((2, 2), (2, 3), (3, 2), (3, 3), (3, 4))
#: Each tile's corners move by up to this share of its size (its own perspective).
CORNER_JITTER = 0.06
#: Photos with a shorter long side are skipped (their tiles would be too small).
MIN_PHOTO_SIDE = 900
#: A set is redrawn (another grid, overlap and photo) while one of its tiles is featureless:
#: fewer than MIN_TEXTURE of its pixels with a Sobel gradient above TEXTURE_GRADIENT (a tile of
#: plain sky, which no method can place).
TEXTURE_GRADIENT = 40.0
MIN_TEXTURE = 0.10
MAX_DRAWS = 50


@dataclass
class TileSet:
    """``tiles``: ``(h, w, 3)`` uint8 RGB; ``photo_H_tile``: (3, 3) each, a tile's pixel -> the
    photo's; ``name``: the photo's file name and the grid; ``overlap``: the set's overlap share."""

    tiles: list
    photo_H_tile: list
    name: str
    overlap: float


def textured(tile: np.ndarray) -> bool:
    """Whether a tile has the texture any method needs (:data:`MIN_TEXTURE`)."""
    g = cv2.cvtColor(tile, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
    return float(np.mean(mag > TEXTURE_GRADIENT)) >= MIN_TEXTURE


def _degrade(img: np.ndarray, rng) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(0.8, 1.2), 0, 1) ** rng.uniform(0.85, 1.15)
    if rng.random() < 0.5:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.0))
    out = np.round(x * 255).astype(np.uint8)
    _, buf = cv2.imencode(".jpg", out[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(70, 96))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()


def make_tile_set(photo: np.ndarray, rng, *, grid=None, overlap=None, name: str = "photo",
                  degrade: bool = True) -> TileSet:
    """Tiles of ``photo`` (``(H, W, 3)`` uint8 RGB) on a grid, each under its own homography."""
    H, W = photo.shape[:2]
    rows, cols = grid if grid is not None else GRIDS[int(rng.integers(len(GRIDS)))]
    o = float(overlap if overlap is not None else rng.uniform(0.2, 0.5))
    span_w, span_h = 0.94 * W, 0.94 * H
    tw = span_w / (cols - (cols - 1) * o)
    th = span_h / (rows - (rows - 1) * o)
    size = (int(round(tw)), int(round(th)))
    x_start, y_start = (W - span_w) / 2, (H - span_h) / 2
    tiles, truth = [], []
    for r in range(rows):
        for c in range(cols):
            x0, y0 = x_start + c * tw * (1 - o), y_start + r * th * (1 - o)
            quad = np.array([[x0, y0], [x0 + tw, y0], [x0 + tw, y0 + th], [x0, y0 + th]])
            quad += rng.uniform(-1, 1, (4, 2)) * CORNER_JITTER * np.array([tw, th])
            quad = np.clip(quad, 0, [W - 1, H - 1])
            box = geo.image_corners(size[1], size[0])
            tile_H_photo = cv2.getPerspectiveTransform(quad.astype(np.float32), box.astype(np.float32))
            tile = cv2.warpPerspective(photo, tile_H_photo, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            tiles.append(_degrade(tile, rng) if degrade else tile)
            truth.append(geo.invert(tile_H_photo))
    order = rng.permutation(len(tiles))  # the stitcher must not rely on the order
    return TileSet([tiles[k] for k in order], [truth[k] for k in order], f"{name} {rows}x{cols}", o)


def mosaic_error(corners: list, ts: TileSet) -> dict:
    """Each tile's corners ``(4, 2)`` in a mosaic frame (None for a tile not placed) against the truth.

    Returns ``{"complete", "placed", "mean_px", "max_px"}``: the mean and largest corner distance
    after the best-fit homography of the mosaic onto the photo (None where not every tile is placed).
    """
    placed = sum(c is not None for c in corners)
    out = {"complete": placed == len(ts.tiles), "placed": placed, "mean_px": None, "max_px": None}
    if not out["complete"]:
        return out
    est = np.concatenate([np.asarray(c, np.float64) for c in corners])
    true = np.concatenate([geo.project(H, geo.image_corners(t.shape[0], t.shape[1]))
                           for H, t in zip(ts.photo_H_tile, ts.tiles)])
    G, _ = cv2.findHomography(est, true, 0)
    if G is None:
        out["complete"] = False
        return out
    d = np.linalg.norm(geo.project(G, est) - true, axis=1)
    out["mean_px"], out["max_px"] = float(d.mean()), float(d.max())
    return out


def ihn_corners(aligner, ts: TileSet) -> list:
    """Every tile's corners in ``ihn stitch``'s mosaic frame (None for a tile it dropped)."""
    from ..stitch import plan

    m = plan(aligner, ts.tiles)
    return [None if r.mosaic_H is None else geo.project(r.mosaic_H, geo.image_corners(r.wh[1], r.wh[0]))
            for r in m.images]


def opencv_corners(ts: TileSet, mode: str) -> list:
    """Every tile's corners in ``cv2.Stitcher``'s panorama (``mode`` ``scans`` or ``panorama``), from
    its cameras through its warper; all None when it fails, None for a tile it left out."""
    stitcher = cv2.Stitcher_create(cv2.Stitcher_SCANS if mode == "scans" else cv2.Stitcher_PANORAMA)
    status, _ = stitcher.stitch([t[:, :, ::-1] for t in ts.tiles])
    out = [None] * len(ts.tiles)
    if status != cv2.Stitcher_OK:
        return out
    used = [int(i) for i in np.asarray(stitcher.component()).reshape(-1)]
    cams = stitcher.cameras()
    focals = sorted(c.focal for c in cams)
    n = len(focals)
    scale = focals[n // 2] if n % 2 else 0.5 * (focals[n // 2 - 1] + focals[n // 2])
    warper = cv2.PyRotationWarper("affine" if mode == "scans" else "spherical", float(scale))
    for cam, k in zip(cams, used):
        h, w = ts.tiles[k].shape[:2]
        K, R = cam.K().astype(np.float32), cam.R.astype(np.float32)
        out[k] = np.array([warper.warpPoint((float(x), float(y)), K, R) for x, y in geo.image_corners(h, w)])
    return out


def run_mosaic_bench(aligner, photos: list, n_sets: int, seed: int, progress=None) -> dict:
    """``n_sets`` tile sets from ``photos`` (paths, cycled; too-small photos skipped), each stitched by
    every method. Returns ``{"sets": [...], "methods": {name: summary}}``."""
    from ..errors import InputError
    from ..imageio import read_image, to_uint8_rgb

    rng = np.random.default_rng(seed)
    usable = [p for p in photos if max(read_image(p).shape[:2]) >= MIN_PHOTO_SIDE]
    if not usable:
        raise InputError(f"no photo with a side of at least {MIN_PHOTO_SIDE} px")
    order = rng.permutation(len(usable))
    draws = 0
    methods = {"ihn": lambda ts: ihn_corners(aligner, ts),
               "opencv-scans": lambda ts: opencv_corners(ts, "scans"),
               "opencv-panorama": lambda ts: opencv_corners(ts, "panorama")}
    rows = []
    for s in range(n_sets):
        for _ in range(MAX_DRAWS):
            p = usable[order[draws % len(usable)]]
            draws += 1
            ts = make_tile_set(to_uint8_rgb(read_image(p)), rng, name=p.rsplit("/", 1)[-1])
            if all(textured(t) for t in ts.tiles):
                break
        else:
            raise InputError(f"no tile set without a featureless tile in {MAX_DRAWS} draws")
        row = {"set": ts.name, "tiles": len(ts.tiles), "overlap": round(ts.overlap, 3)}
        for name, fn in methods.items():
            if progress:
                progress(f"set {s + 1}/{n_sets}: {name}")
            t0 = time.perf_counter()
            try:
                err = mosaic_error(fn(ts), ts)
            except cv2.error as e:  # OpenCV's stitcher can raise instead of failing politely
                err = {"complete": False, "placed": 0, "mean_px": None, "max_px": None, "error": str(e)[:200]}
            err["seconds"] = round(time.perf_counter() - t0, 2)
            row[name] = err
        rows.append(row)
    summary = {}
    for name in methods:
        done = [r[name] for r in rows if r[name]["complete"]]
        summary[name] = {"completed": len(done), "sets": len(rows),
                         "mean_px": float(np.mean([d["mean_px"] for d in done])) if done else None,
                         "seconds_per_set": float(np.mean([r[name]["seconds"] for r in rows]))}
    both = [r for r in rows if all(r[m]["complete"] for m in methods)]
    for name in methods:
        summary[name]["mean_px_on_sets_all_complete"] = (float(np.mean([r[name]["mean_px"] for r in both]))
                                                         if both else None)
    return {"seed": seed, "sets": rows, "methods": summary, "sets_all_complete": len(both),
            "sets_drawn": draws}
