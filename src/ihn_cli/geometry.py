"""Homography geometry: corner displacements, DLT, frames, composition, errors.

Convention
----------
* A homography ``tgt_H_src`` maps a *source* pixel ``(x, y, 1)`` to the *target* pixel
  it shows, ``tgt ~ tgt_H_src @ src``; it is normalised so that ``H[2, 2] == 1``.
* Pixel centres sit at integer coordinates (OpenCV's frame): the top-left pixel's centre is
  ``(0, 0)`` and an image of width ``w`` spans ``x`` in ``[-0.5, w - 0.5]``.
* The four corners of an ``h x w`` image are the centres of its corner pixels, in the order
  top-left, top-right, bottom-right, bottom-left (clockwise): ``(0, 0), (w-1, 0), (w-1, h-1), (0, h-1)``.
* A corner displacement ``disp`` of shape ``(B, 4, 2)`` says where each source corner lands in
  the target, relative to where it was: ``tgt_corner = src_corner + disp``. This is the
  paper's 4-point parameterisation.

* A *usable* homography (:func:`homography_defect`) is a finite, invertible ``(3, 3)`` matrix; a
  usable estimate for an ``h x w`` source also keeps the source a picture rather than a fold of
  it: the horizon (``w = 0``) outside the image, the corners still clockwise, a non-zero area.

Every function takes torch tensors or numpy arrays and answers in the same kind (except the
validity check, numpy only); numpy in, float64 numpy out, without importing torch. Batched
functions accept a leading batch dimension ``B`` (or none, for a single matrix).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "image_corners",
    "dlt",
    "disp_to_H",
    "H_to_disp",
    "project",
    "project_many",
    "weighted_dlt",
    "compose",
    "invert",
    "normalize",
    "resize_H",
    "frame_scale",
    "model_to_image_H",
    "image_to_model_H",
    "corner_error",
    "corner_shift",
    "overlap_shift",
    "DEFECTS",
    "homography_defect",
    "is_proper",
]


def _torch():
    import torch

    return torch


def _is_np(x) -> bool:
    return isinstance(x, np.ndarray) or np.isscalar(x) or isinstance(x, (list, tuple))


def _as_torch(x, dtype=None):
    torch = _torch()
    if isinstance(x, torch.Tensor):
        return x if dtype is None else x.to(dtype)
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype or torch.float64)


def _back(x, like_np: bool):
    return x.detach().cpu().numpy() if like_np else x


def image_corners(h: int, w: int, like=None):
    """The four corner pixel centres of an ``h x w`` image, TL, TR, BR, BL: ``(4, 2)`` as (x, y).

    Returns a float64 numpy array, or a tensor with ``like``'s dtype and device when ``like`` is one.
    """
    pts = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    if like is None or isinstance(like, np.ndarray):
        return pts
    torch = _torch()
    return torch.as_tensor(pts, dtype=like.dtype if like.is_floating_point() else torch.float32, device=like.device)


def dlt(src_pts, dst_pts):
    """The homography that maps 4 source points exactly onto 4 target points (the DLT).

    Args:
        src_pts: ``(B, 4, 2)`` or ``(4, 2)`` points (x, y) in the source frame.
        dst_pts: same shape, the matching points in the target frame.
    Returns:
        ``tgt_H_src`` of shape ``(B, 3, 3)`` (or ``(3, 3)``), ``H[2, 2] = 1``; the same result as
        ``cv2.getPerspectiveTransform(src, dst)``. Solved in float32 at least (float64 kept),
        whatever the input dtype, since bf16 cannot solve an 8x8 system.
    """
    like_np = _is_np(src_pts)
    if like_np and _is_np(dst_pts):
        return _dlt_np(np.asarray(src_pts, np.float64), np.asarray(dst_pts, np.float64))
    torch = _torch()
    src = _as_torch(src_pts)
    dst = _as_torch(dst_pts)
    single = src.dim() == 2
    if single:
        src, dst = src[None], dst[None]
    out_dtype = src.dtype
    work = torch.float64 if src.dtype == torch.float64 else torch.float32
    src, dst = src.to(work), dst.to(work)
    x, y = src[..., 0], src[..., 1]
    u, v = dst[..., 0], dst[..., 1]
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    # Two rows per correspondence of the standard 8-unknown system with h33 = 1.
    rows_u = torch.stack([x, y, one, zero, zero, zero, -u * x, -u * y], dim=-1)
    rows_v = torch.stack([zero, zero, zero, x, y, one, -v * x, -v * y], dim=-1)
    A = torch.cat([rows_u, rows_v], dim=1)  # (B, 8, 8)
    b = torch.cat([u, v], dim=1)  # (B, 8)
    h = torch.linalg.solve(A, b[..., None])[..., 0]
    H = torch.cat([h, torch.ones_like(h[:, :1])], dim=1).view(-1, 3, 3)
    if out_dtype.is_floating_point and out_dtype in (torch.float32, torch.float64):
        H = H.to(out_dtype)
    H = H[0] if single else H
    return _back(H, like_np)


def _dlt_np(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """:func:`dlt` in float64 numpy."""
    single = src.ndim == 2
    if single:
        src, dst = src[None], dst[None]
    x, y, u, v = src[..., 0], src[..., 1], dst[..., 0], dst[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    rows_u = np.stack([x, y, one, zero, zero, zero, -u * x, -u * y], axis=-1)
    rows_v = np.stack([zero, zero, zero, x, y, one, -v * x, -v * y], axis=-1)
    A = np.concatenate([rows_u, rows_v], axis=1)
    b = np.concatenate([u, v], axis=1)
    h = np.linalg.solve(A, b[..., None])[..., 0]
    H = np.concatenate([h, np.ones_like(h[:, :1])], axis=1).reshape(-1, 3, 3)
    return H[0] if single else H


def disp_to_H(disp, h: int, w: int):
    """``tgt_H_src`` from the corner displacement of an ``h x w`` source frame.

    Args:
        disp: ``(B, 4, 2)`` (or ``(4, 2)``) displacement of the TL, TR, BR, BL corners.
    Returns:
        ``(B, 3, 3)`` (or ``(3, 3)``) homography.
    """
    like_np = _is_np(disp)
    if like_np:
        d = np.asarray(disp, np.float64)
        c = image_corners(h, w)
        return _dlt_np(np.broadcast_to(c, d.shape), c + d)
    d = _as_torch(disp)
    c = image_corners(h, w, like=d)
    c = c.expand_as(d) if d.dim() == 3 else c
    if like_np:
        return _back(dlt(c, c + d), like_np)
    return _rect_to_quad(c + d, h, w)


def _rect_to_quad(quad, h: int, w: int):
    """``tgt_H_src`` mapping the corners of an ``h x w`` frame onto ``quad`` ``(B, 4, 2)`` (TL, TR, BR, BL).

    Closed form (Heckbert's square-to-quad mapping, then the frame's scale), the same homography as
    :func:`dlt` without building and solving the 8x8 system: a few batched element-wise ops, which
    matters in the network's iterations (about 3x fewer kernel calls). Float32 at least, like :func:`dlt`.
    """
    torch = _torch()
    single = quad.dim() == 2
    q = quad[None] if single else quad
    q = q.to(torch.float64 if q.dtype == torch.float64 else torch.float32)
    p0, p1, p2, p3 = q.unbind(-2)  # (B, 2) each
    s = p0 - p1 + p2 - p3
    d1, d2 = p1 - p2, p3 - p2
    # The three 2-D cross products den = d1 x d2, g' = s x d2, h' = d1 x s in one go.
    a = torch.stack([d1, s, d1], dim=1)
    b = torch.stack([d2, d2, s], dim=1)
    t = a * b.flip(-1)
    cross = t[..., 0] - t[..., 1]  # (B, 3)
    gh = cross[:, 1:] / cross[:, :1]  # (B, 2): the perspective terms of the unit square's mapping
    # Columns 0 and 1 of the unit-square mapping: p1 (1 + g) - p0 and p3 (1 + h) - p0, each (x, y).
    cols = q[:, 1::2] * (1 + gh)[..., None] - p0[:, None]  # (B, 2 columns, 2 rows)
    top = torch.cat([cols.transpose(1, 2), p0[..., None]], dim=-1)  # (B, 2, 3)
    bottom = torch.cat([gh, torch.ones_like(gh[:, :1])], dim=-1)[:, None]  # (B, 1, 3)
    # Unit square -> frame: divide the x and y columns by (w - 1) and (h - 1).
    scale = torch.tensor([1.0 / (w - 1), 1.0 / (h - 1), 1.0], dtype=q.dtype, device=q.device)
    H = torch.cat([top, bottom], dim=1) * scale
    return H[0] if single else H


def project(H, pts):
    """Apply a homography to points.

    Args:
        H: ``(B, 3, 3)`` or ``(3, 3)``.
        pts: ``(B, N, 2)`` or ``(N, 2)`` points (x, y).
    Returns:
        the projected points, same shape as ``pts``.
    """
    like_np = _is_np(pts)
    if like_np and _is_np(H):
        H, p = np.asarray(H, np.float64), np.asarray(pts, np.float64)
        ph = p @ np.swapaxes(H[..., :, :2], -1, -2) + H[..., None, :, 2]  # [p, 1] @ H^T
        return ph[..., :2] / ph[..., 2:3]
    torch = _torch()
    H = _as_torch(H)
    p = _as_torch(pts).to(H.dtype)
    ones = torch.ones_like(p[..., :1])
    ph = torch.cat([p, ones], dim=-1) @ H.transpose(-1, -2)
    out = ph[..., :2] / ph[..., 2:3]
    return _back(out, like_np)


def project_many(H, pts: np.ndarray) -> np.ndarray:
    """:func:`project` of many points by OpenCV (``cv2.perspectiveTransform``), several times faster
    for tens of thousands of points. ``H`` ``(3, 3)``, ``pts`` ``(N, 2)`` float64 (x, y) -> ``(N, 2)``
    float64. Where a point maps to the horizon (``w`` near 0) OpenCV answers ``(0, 0)``; those points
    are projected again by :func:`project` (inf, NaN or huge, as it gives them)."""
    import cv2

    pts = np.asarray(pts, np.float64)
    out = cv2.perspectiveTransform(pts[None], np.asarray(H, np.float64))[0]
    horizon = (out[:, 0] == 0) & (out[:, 1] == 0)
    if horizon.any():
        with np.errstate(all="ignore"):
            out[horizon] = project(H, pts[horizon])
    return out


def weighted_dlt(src_pts: np.ndarray, dst_pts: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """The homography ``dst ~ H @ src`` of ``N >= 4`` point pairs by weighted least squares on the
    algebraic error (the DLT with ``h33 = 1``, each pair's two rows times ``sqrt(weight)``), numpy.

    Args:
        src_pts, dst_pts: ``(N, 2)`` float64 points (x, y).
        weights: ``(N,)`` non-negative, each pair's weight.
    Both point sets are normalised by one similarity, from ``src_pts`` (centroid at 0, mean distance
    sqrt 2): the conditioning of Hartley's normalisation where the two sets are close (a residual
    motion). With exact points and equal weights, the same answer as ``cv2.findHomography(src, dst, 0)``.
    Returns:
        ``(3, 3)`` float64, ``H[2, 2] = 1``, or None when the system gives no finite answer.
    """
    p, q, w = np.asarray(src_pts, np.float64), np.asarray(dst_pts, np.float64), np.asarray(weights, np.float64)
    mu, sc = p.mean(axis=0), np.sqrt(2.0) / max(float(np.mean(np.linalg.norm(p - p.mean(axis=0), axis=1))), 1e-9)
    T = np.array([[sc, 0, -sc * mu[0]], [0, sc, -sc * mu[1]], [0, 0, 1.0]])
    pn, qn = (p - mu) * sc, (q - mu) * sc
    x, y, u, v = pn[:, 0], pn[:, 1], qn[:, 0], qn[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    A = np.concatenate([np.stack([x, y, one, zero, zero, zero, -u * x, -u * y], 1),
                        np.stack([zero, zero, zero, x, y, one, -v * x, -v * y], 1)])
    b = np.concatenate([u, v])
    sw = np.sqrt(np.concatenate([w, w]))
    h, *_ = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)
    H = np.linalg.inv(T) @ np.append(h, 1.0).reshape(3, 3) @ T
    return normalize(H) if np.all(np.isfinite(H)) else None


def H_to_disp(H, h: int, w: int):
    """The corner displacement ``(B, 4, 2)`` of an ``h x w`` source frame under ``tgt_H_src``."""
    like_np = _is_np(H)
    if like_np:
        Hn = np.asarray(H, np.float64)
        c = image_corners(h, w)
        c = np.broadcast_to(c, (Hn.shape[0], 4, 2)) if Hn.ndim == 3 else c
        return project(Hn, c) - c
    Ht = _as_torch(H)
    c = image_corners(h, w, like=Ht)
    c = c.expand(Ht.shape[0], 4, 2) if Ht.dim() == 3 else c
    return _back(project(Ht, c) - c, like_np)


def normalize(H):
    """Scale ``(..., 3, 3)`` homographies so that ``H[2, 2] == 1``."""
    if _is_np(H):
        H = np.asarray(H, dtype=np.float64)
        return H / H[..., 2:3, 2:3]
    return H / H[..., 2:3, 2:3]


def compose(a_H_b, b_H_c):
    """``a_H_c = a_H_b @ b_H_c``, normalised. Shapes ``(B, 3, 3)`` or ``(3, 3)``."""
    if _is_np(a_H_b) and _is_np(b_H_c):
        return normalize(np.asarray(a_H_b, np.float64) @ np.asarray(b_H_c, np.float64))
    return normalize(_as_torch(a_H_b) @ _as_torch(b_H_c))


def invert(H):
    """``src_H_tgt`` from ``tgt_H_src``, normalised. Shapes ``(B, 3, 3)`` or ``(3, 3)``."""
    if _is_np(H):
        return normalize(np.linalg.inv(np.asarray(H, np.float64)))
    return normalize(_torch().linalg.inv(H))


def frame_scale(from_wh, to_wh, like=None):
    """The matrix that maps a pixel of an image of size ``from_wh`` to the same scene point
    after resizing it to ``to_wh`` (pixel-centre convention: ``x' = (x + 0.5) * w'/w - 0.5``).

    Returns ``(3, 3)`` float64 numpy, or a tensor like ``like``.
    """
    (fw, fh), (tw, th) = from_wh, to_wh
    sx, sy = tw / fw, th / fh
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], dtype=np.float64)
    if like is None or isinstance(like, np.ndarray):
        return S
    return _torch().as_tensor(S, dtype=like.dtype, device=like.device)


def resize_H(H, src_from, src_to, tgt_from, tgt_to):
    """Re-express ``tgt_H_src`` after resizing the source from ``src_from`` to ``src_to`` (w, h)
    and the target from ``tgt_from`` to ``tgt_to``: ``S_tgt @ H @ S_src^-1``.

    Shapes ``(B, 3, 3)`` or ``(3, 3)``.
    """
    like = None if _is_np(H) else H
    S_src_inv = np.linalg.inv(frame_scale(src_from, src_to))
    S_tgt = frame_scale(tgt_from, tgt_to)
    if like is None:
        return normalize(S_tgt @ np.asarray(H, np.float64) @ S_src_inv)
    torch = _torch()
    a = torch.as_tensor(S_tgt, dtype=H.dtype, device=H.device)
    b = torch.as_tensor(S_src_inv, dtype=H.dtype, device=H.device)
    return normalize(a @ H @ b)


def model_to_image_H(model_H, src_wh, tgt_wh, model_wh=(128, 128)):
    """From ``tgt_H_src`` in the model's ``model_wh`` frame (both images resized to it)
    to ``tgt_H_src`` in the images' own pixels (sizes ``src_wh`` and ``tgt_wh``, (w, h))."""
    return resize_H(model_H, model_wh, src_wh, model_wh, tgt_wh)


def image_to_model_H(H, src_wh, tgt_wh, model_wh=(128, 128)):
    """Inverse of :func:`model_to_image_H`."""
    return resize_H(H, src_wh, model_wh, tgt_wh, model_wh)


def corner_error(H_est, H_gt, h: int, w: int):
    """Average corner error (ACE): the mean distance in target pixels between where the
    estimate and the truth send the four corners of the ``h x w`` source.

    Shapes ``(B, 3, 3)`` -> ``(B,)`` (or ``(3, 3)`` -> scalar). The mean of it over a set is the MACE.
    """
    like_np = _is_np(H_est) and _is_np(H_gt)
    if like_np:
        a, b = np.asarray(H_est, np.float64), np.asarray(H_gt, np.float64)
        c = image_corners(h, w)
        c = np.broadcast_to(c, (a.shape[0], 4, 2)) if a.ndim == 3 else c
        return np.linalg.norm(project(a, c) - project(b, c), axis=-1).mean(axis=-1)
    torch = _torch()
    a, b = _as_torch(H_est), _as_torch(H_gt)
    a, b = a.to(torch.float64), b.to(torch.float64)
    c = image_corners(h, w, like=a)
    if a.dim() == 3:
        c = c.expand(a.shape[0], 4, 2)
    err = (project(a, c) - project(b, c)).norm(dim=-1).mean(dim=-1)
    return _back(err, like_np)


def corner_shift(H_a, H_b, src_wh) -> float:
    """The largest distance, target pixels, between where ``H_a`` and ``H_b`` (``(3, 3)``) send the
    four corners of a source of size ``src_wh = (w, h)``: how far one estimate is from another."""
    c = image_corners(int(src_wh[1]), int(src_wh[0]))
    return float(np.max(np.linalg.norm(project(H_a, c) - project(H_b, c), axis=1)))


def overlap_shift(H_a, H_b, src_wh, tgt_wh, n: int = 16) -> float:
    """As :func:`corner_shift`, over the ``n x n`` grid points of the source that ``H_a`` sends into
    the target (``tgt_wh``; the corners where fewer than four): how far the part both images show
    moves. With a strong tilt or zoom the corners land far outside the target (extrapolation)."""
    g = np.stack(np.meshgrid(np.linspace(0, src_wh[0] - 1, n), np.linspace(0, src_wh[1] - 1, n)), -1).reshape(-1, 2)
    a = project(np.asarray(H_a, np.float64), g)
    inside = np.all((a >= -0.5) & (a <= np.asarray(tgt_wh) - 0.5), axis=1)
    if inside.sum() < 4:
        return corner_shift(H_a, H_b, src_wh)
    return float(np.max(np.linalg.norm(a[inside] - project(H_b, g[inside]), axis=1)))


#: What :func:`homography_defect` may answer -> the phrase for messages ("homography ..." /
#: "the network's estimate ...").
DEFECTS = {
    "shape": "is not a 3x3 matrix",
    "non-finite": "has non-finite entries (NaN or inf)",
    "singular": "is singular or ill-conditioned (not invertible)",
    "horizon": "is degenerate (the horizon crosses the source image)",
    "flip": "is degenerate (it flips the source over)",
    "collapse": "is degenerate (the source collapses to a point)",
}

# Below this ratio of singular values a matrix is not invertible in float64 in any useful sense.
_SINGULAR_RATIO = 1e-12
# A source whose projection covers less than this share of its own area has collapsed.
_MIN_AREA_RATIO = 1e-4


def homography_defect(H, src_wh=None) -> str | None:
    """Why ``H`` is not a usable ``tgt_H_src``, or None when it is (numpy; any scale of ``H``).

    Args:
        H: anything ``np.asarray`` takes, meant as ``(3, 3)``.
        src_wh: the source's ``(w, h)``, or None to check only what warping needs.
    Returns:
        None, or a key of :data:`DEFECTS`:

        * ``shape``, ``non-finite``, ``singular`` (singular or ill-conditioned: smallest / largest
          singular value of ``H / max|H|`` below 1e-12): what any warp needs.
        * with ``src_wh``: ``horizon``: ``w`` (the homogeneous coordinate) changes sign between
          the four corners, so part of the source lands behind the camera or at infinity; as w is
          affine in ``(x, y)``, one sign at the corners is one sign on the whole image (``H`` is
          defined up to scale, so that sign may be negative). ``flip``: with w of one sign the
          projected corners form a convex quadrilateral, clockwise (TL, TR, BR, BL, y down) unless
          the source is mirrored or folded flat. ``collapse``: that quadrilateral's area is below
          1e-4 of the source's ``w * h``.
    """
    a = np.asarray(H, dtype=np.float64)
    if a.shape != (3, 3):
        return "shape"
    if not np.all(np.isfinite(a)):
        return "non-finite"
    # Judged on H / max|H| (H's scale does not matter): entries of 1e300 neither overflow the
    # SVD nor read as singular.
    peak = np.abs(a).max()
    if peak == 0:
        return "singular"
    s = np.linalg.svd(a / peak, compute_uv=False)
    if s[-1] / s[0] < _SINGULAR_RATIO:
        return "singular"
    if src_wh is None:
        return None
    w, h = int(src_wh[0]), int(src_wh[1])
    ph = np.c_[image_corners(h, w), np.ones(4)] @ a.T
    z = ph[:, 2]
    if z[0] == 0 or np.any(z * np.sign(z[0]) <= 0):
        return "horizon"
    c = ph[:, :2] / z[:, None]
    if not np.all(np.isfinite(c)):
        return "non-finite"
    edges = np.roll(c, -1, axis=0) - c
    nxt = np.roll(edges, -1, axis=0)
    if np.any(edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0] <= 0):
        return "flip"
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if area < _MIN_AREA_RATIO * w * h:
        return "collapse"
    return None


def is_proper(H, src_wh) -> bool:
    """Whether ``H`` is a usable ``tgt_H_src`` for a source of size ``src_wh = (w, h)``
    (:func:`homography_defect` finds nothing)."""
    return homography_defect(H, src_wh) is None
