"""The crop of a stabilised video: the largest rectangle of the frame's aspect valid in every frame.

Frame ``k`` warped by its correction ``B_k`` covers the convex quadrilateral ``B_k(frame)`` of the
output; a pixel of the output is valid in every frame when it lies inside all of them. Each
quadrilateral's edges are half-planes ``n . p <= d``; a rectangle centred at ``c`` with half sizes
``t (w/2, h/2)`` lies inside one when ``n . c + t (|n_x| w/2 + |n_y| h/2) <= d``. The largest ``t``
for a centre is a minimum of affine functions of ``c`` (concave), maximised here on a grid of
centres refined around the best one. Pixel centres at integer coordinates; a ``w x h`` frame
spans ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``.
"""

from __future__ import annotations

import numpy as np

from .. import geometry as geo

__all__ = ["Crop", "centred", "half_planes", "invalid_frames", "largest_valid"]


class Crop(tuple):
    """``(x, y, w, h)`` in the output frame's pixels (integers, ``w`` and ``h`` even)."""

    def __new__(cls, x, y, w, h):
        return super().__new__(cls, (int(x), int(y), int(w), int(h)))

    def to_dict(self, wh) -> dict:
        x, y, w, h = self
        return {"x": x, "y": y, "width": w, "height": h, "area_kept": round(w * h / (wh[0] * wh[1]), 4)}


def _quads(B: np.ndarray, wh) -> np.ndarray:
    w, h = wh
    box = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return np.stack([geo.project(H, box) for H in B])


def half_planes(B: np.ndarray, wh) -> tuple[np.ndarray, np.ndarray]:
    """``(n (4T, 2), d (4T,))``: ``n . p <= d`` inside every ``B_k(frame)``."""
    q = _quads(B, wh)  # (T, 4, 2)
    a, b = q, np.roll(q, -1, axis=1)
    e = b - a
    n = np.stack([e[..., 1], -e[..., 0]], -1)  # a normal of each edge
    centre = q.mean(1, keepdims=True)
    flip = np.sum(n * (centre - a), -1) > 0  # make it point outwards
    n[flip] *= -1
    d = np.sum(n * a, -1)
    return n.reshape(-1, 2), d.reshape(-1)


def _t(n, d, c, half, chunk: int = 2048):
    """The largest scale t for each centre ``c (G, 2)``: the half-planes taken ``chunk`` at a time,
    so that memory stays flat however long the video (4 half-planes per frame)."""
    reach = np.abs(n[:, 0]) * half[0] + np.abs(n[:, 1]) * half[1]  # (P,)
    t = np.full(len(c), np.inf)
    for s in range(0, len(n), chunk):
        sl = slice(s, s + chunk)
        t = np.minimum(t, np.min((d[None, sl] - c @ n[sl].T) / reach[None, sl], axis=1))
    return t


def _rect(left, top, right, bottom, wh) -> Crop:
    """The whole pixels inside ``[left, right] x [top, bottom]`` (continuous coordinates), each side
    cut to an even count (video codecs want even sizes), at least 2."""
    W, H = wh
    x0, y0 = int(np.ceil(left + 0.5 - 1e-9)), int(np.ceil(top + 0.5 - 1e-9))
    x1, y1 = int(np.floor(right + 0.5 + 1e-9)), int(np.floor(bottom + 0.5 + 1e-9))
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    w, h = max(2, (x1 - x0) // 2 * 2), max(2, (y1 - y0) // 2 * 2)
    return Crop(min(x0, W - w), min(y0, H - h), w, h)


def largest_valid(B: np.ndarray, wh) -> Crop:
    """The largest rectangle of the frame's aspect inside every ``B_k(frame)`` (and the frame)."""
    W, H = wh
    n, d = half_planes(np.concatenate([B, np.eye(3)[None]]), wh)
    half = np.array([W / 2, H / 2])
    lo, hi = np.array([-0.5, -0.5]), np.array([W - 0.5, H - 0.5])
    best_c, best_t = (lo + hi) / 2, -np.inf
    for _ in range(6):
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 21), np.linspace(lo[1], hi[1], 21))
        c = np.stack([gx.ravel(), gy.ravel()], 1)
        t = _t(n, d, c, half)
        k = int(np.argmax(t))
        if t[k] > best_t:
            best_c, best_t = c[k], t[k]
        span = (hi - lo) / 10
        lo, hi = best_c - span, best_c + span
    t = max(0.0, min(1.0, best_t))
    (cx, cy), (hw, hh) = best_c, t * half
    return _rect(cx - hw, cy - hh, cx + hw, cy + hh, wh)


def centred(wh, ratio: float) -> Crop:
    """The centred rectangle of ``ratio`` times each side."""
    W, H = wh
    cx, cy, hw, hh = (W - 1) / 2, (H - 1) / 2, W * ratio / 2, H * ratio / 2
    return _rect(cx - hw, cy - hh, cx + hw, cy + hh, wh)


def invalid_frames(B: np.ndarray, wh, crop: Crop) -> int:
    """How many frames leave part of ``crop`` uncovered (black) after their correction."""
    x, y, w, h = crop
    corners = np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y - 0.5], [x + w - 0.5, y + h - 0.5], [x - 0.5, y + h - 0.5]])
    n, d = half_planes(B, wh)
    inside = (corners @ n.T <= d[None] + 1e-6).all(0).reshape(len(B), 4).all(1)
    return int((~inside).sum())
