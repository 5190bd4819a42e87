"""Smoothing a camera path: Gaussian, or the L1-optimal path of Grundmann, Kwatra and Essa
(Auto-directed video stabilization with robust L1 optimal camera paths, CVPR 2011) as a linear
program.

The path is parametrised by where it puts the frame's four corners: ``x (T, 8)``, the corners of
frame ``k`` in frame 0's pixels (``C_k`` applied to them). Each of the 8 signals is smoothed; the
smooth camera ``S_k`` is the homography from the frame's corners to the smoothed ones, and frame
``k`` is warped by the correction ``B_k = inv(S_k) C_k`` (frame k's pixel -> the output's pixel).

* ``gaussian``: a Gaussian of ``sigma`` frames (a local linear fit near the ends, where the
  window is cut); with a ``bound`` the correction is clipped to it.
* ``l1``: minimise ``w1 |D s|_1 + w2 |D^2 s|_1 + w3 |D^3 s|_1`` (the paper's weights 10, 1, 100:
  the path is made of constant, constant-velocity and smoothly-changing segments) under
  ``|s - x| <= bound`` (each corner moves at most ``bound`` px: the crop window stays inside the
  frame), solved with ``scipy.optimize.linprog`` (HiGHS). Needs scipy (the ``stabilize`` extra).
"""

from __future__ import annotations

import numpy as np

from .. import geometry as geo
from ..errors import ModelError

__all__ = ["L1_WEIGHTS", "METHODS", "corner_path", "corrections", "gaussian", "l1_optimal", "path_from_corners"]

METHODS = ("gaussian", "l1")
L1_WEIGHTS = (10.0, 1.0, 100.0)


def corner_path(C: np.ndarray, wh) -> np.ndarray:
    """``(T, 8)``: frame k's corners (TL, TR, BR, BL; x, y each) in frame 0's pixels under ``C (T, 3, 3)``."""
    c = geo.image_corners(wh[1], wh[0])
    return np.stack([geo.project(H, c).reshape(-1) for H in C])


def gaussian(x: np.ndarray, sigma: float) -> np.ndarray:
    """Each column of ``x (T, D)`` smoothed by a Gaussian of ``sigma`` frames (``<= 0``: a copy).

    A Gaussian-weighted local linear fit, whose value at each frame is the Gaussian average where
    the window is whole; near the ends, where it is cut, the fit follows the path's trend (a pan
    stays a pan to the last frame, and the end frames are smoothed too, not pinned to their data).
    """
    x = np.asarray(x, np.float64)
    T = len(x)
    if sigma <= 0 or T < 3:
        return x.copy()
    r = min(int(np.ceil(3 * sigma)), T - 1)
    u = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (u / sigma) ** 2)

    def win(a, kern):  # sum over j of kern[j - t] a[j], the window cut at the ends
        return np.convolve(np.pad(a, (r, r)), kern[::-1], mode="valid")

    one = np.ones(T)
    s0, s1, s2 = win(one, k), win(one, k * u), win(one, k * u * u)
    det = s0 * s2 - s1 * s1
    out = np.empty_like(x)
    for d in range(x.shape[1]):
        x0, x1 = win(x[:, d], k), win(x[:, d], k * u)
        out[:, d] = (s2 * x0 - s1 * x1) / det
    return out


def _linprog():
    try:
        from scipy import sparse
        from scipy.optimize import linprog
    except ImportError:
        raise ModelError("--method l1 needs scipy", hint="pip install 'ihn-cli[stabilize]'") from None
    return linprog, sparse


def l1_optimal(x: np.ndarray, bound, weights=L1_WEIGHTS) -> np.ndarray:
    """The L1-optimal smoothing of each column of ``x (T, D)`` within ``bound`` (scalar or ``(D,)``) of it."""
    linprog, sparse = _linprog()
    x = np.asarray(x, np.float64)
    T, D = x.shape
    b = np.broadcast_to(np.asarray(bound, np.float64), (D,))
    orders = [o for o in (1, 2, 3) if T > o]
    diffs = []
    for o in orders:  # the o-th difference operator, (T - o, T)
        d = sparse.identity(T, format="csr")
        for _ in range(o):
            d = (d[1:] - d[:-1]).tocsr()
        diffs.append(d)
    n_e = [d.shape[0] for d in diffs]
    n = T + sum(n_e)
    cost = np.concatenate([np.zeros(T)] + [np.full(m, weights[o - 1]) for o, m in zip(orders, n_e)])
    rows = []
    off = T
    for d, m in zip(diffs, n_e):
        E = sparse.csr_matrix((np.ones(m), (np.arange(m), off + np.arange(m))), shape=(m, n))
        Dfull = sparse.hstack([d, sparse.csr_matrix((m, n - T))]).tocsr()
        rows += [Dfull - E, -Dfull - E]  # |D s| <= e
        off += m
    A = sparse.vstack(rows).tocsr()
    out = np.empty_like(x)
    for j in range(D):
        bounds = [(x[t, j] - b[j], x[t, j] + b[j]) for t in range(T)] + [(0, None)] * (n - T)
        res = linprog(cost, A_ub=A, b_ub=np.zeros(A.shape[0]), bounds=bounds, method="highs")
        out[:, j] = res.x[:T] if res.status == 0 else x[:, j]
    return out


def path_from_corners(s: np.ndarray, wh) -> np.ndarray:
    """``(T, 3, 3)``: the homography from the frame's corners to each row of ``s (T, 8)``."""
    c = geo.image_corners(wh[1], wh[0])
    return geo.dlt(np.broadcast_to(c, (len(s), 4, 2)), np.asarray(s, np.float64).reshape(-1, 4, 2))


def corrections(C: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``B_k = inv(S_k) C_k`` (T, 3, 3): frame k's pixel -> the stabilised output's pixel."""
    return np.stack([geo.compose(geo.invert(s), c) for s, c in zip(S, C)])
