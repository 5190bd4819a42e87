"""One global adjustment of every image's homography to the reference image.

Unknowns: ``ref_H_k`` for every image ``k`` of the component (the reference's is the identity),
8 parameters each (``H[2, 2] = 1``). Data: for every pair ``(i, j)`` with its estimate ``j_H_i``,
points ``p`` of image ``i`` that land inside image ``j`` (:func:`pair_points`: the overlap
search's keypoints, where the scene has texture; a grid where there are too few) and their images
``q = j_H_i p``. Cost: ``sum |proj(ref_H_i p) - proj(ref_H_j q)|^2`` in the reference's pixels,
minimised by Levenberg-Marquardt (analytic Jacobian, coordinates scaled to about 1, the normal
equations summed pair by pair) from the chain of the most confident pairs (a maximum spanning
tree).

Robust to one bad pair (and a few): a pair's disagreement is the RMS distance, in image ``j``'s
pixels, between ``j_H_i p`` and what the adjusted homographies say (``inv(ref_H_j) ref_H_i p``).
While a pair disagrees by more than :data:`MAX_DISAGREEMENT_PX`, the pair on a cycle that the
others contradict (cycle consistency) is dropped and the adjustment solved again (:func:`adjust`).
A pair whose images have no other path is kept (nothing to check it against).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import geometry as geo

__all__ = [
    "GRID",
    "MAX_DISAGREEMENT_PX",
    "MAX_POINTS",
    "Edge",
    "adjust",
    "disagreement",
    "grid_points",
    "pair_points",
    "solve",
    "spanning_chain",
]

#: Points per side of the grid laid over image i to find the overlap's correspondences.
GRID = 12
#: At most this many of a pair's keypoints are used by the adjustment.
MAX_POINTS = 150
#: A pair disagreeing with the adjustment by more than this (px of its target image) is suspect.
MAX_DISAGREEMENT_PX = 3.0


@dataclass
class Edge:
    """A pair used by the adjustment: ``j_H_i`` (3, 3), its weight (the confidence) and the
    correspondences ``p`` (M, 2) in image i, ``q = j_H_i p`` (M, 2) in image j."""

    i: int
    j: int
    j_H_i: np.ndarray
    weight: float
    p: np.ndarray
    q: np.ndarray


def pair_points(j_H_i, points, wh_i, wh_j, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The correspondences a pair gives the adjustment: ``points`` (N, 2) of image i (where the
    pair's alignment has texture to rest on) that ``j_H_i`` sends inside image j, at most
    ``max_points`` of them (evenly taken), and their images: ``(p, q)``, each ``(M, 2)``. Fewer
    than 8 (or no points): :func:`grid_points`.

    A homography fitted to an overlap's textured part may be far off over its plain part; points
    spread there would let that extrapolation pull the images' placements."""
    if points is not None and len(points):
        p = np.asarray(points, np.float64)
        q = geo.project(np.asarray(j_H_i, np.float64), p)
        inside = (q[:, 0] >= 0) & (q[:, 0] <= wh_j[0] - 1) & (q[:, 1] >= 0) & (q[:, 1] <= wh_j[1] - 1)
        p, q = p[inside], q[inside]
        if len(p) > max_points:
            keep = np.linspace(0, len(p) - 1, max_points).round().astype(int)
            p, q = p[keep], q[keep]
        if len(p) >= 8:
            return p, q
    return grid_points(j_H_i, wh_i, wh_j)


def grid_points(j_H_i, wh_i, wh_j, n: int = GRID) -> tuple[np.ndarray, np.ndarray]:
    """The points of an ``n x n`` grid over image i that ``j_H_i`` sends inside image j: ``(p, q)``,
    each ``(M, 2)``; a finer grid where fewer than 8 land inside."""
    for k in (n, 3 * n):
        xs = np.linspace(0, wh_i[0] - 1, k)
        ys = np.linspace(0, wh_i[1] - 1, k)
        p = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        q = geo.project(np.asarray(j_H_i, np.float64), p)
        inside = (q[:, 0] >= 0) & (q[:, 0] <= wh_j[0] - 1) & (q[:, 1] >= 0) & (q[:, 1] <= wh_j[1] - 1)
        if inside.sum() >= 8:
            break
    return p[inside], q[inside]


def spanning_chain(edges: list[Edge], ref: int) -> dict[int, np.ndarray]:
    """``ref_H_k`` for every node reached from ``ref`` along the maximum-weight spanning tree
    (Prim): each image placed through its most confident pair."""
    placed = {ref: np.eye(3)}
    while True:
        best = None
        for e in edges:
            for a, b in ((e.i, e.j), (e.j, e.i)):
                # an edge from a placed image b to an unplaced a: ref_H_a = ref_H_b @ b_H_a
                if b in placed and a not in placed and (best is None or e.weight > best[0]):
                    b_H_a = e.j_H_i if b == e.j else geo.invert(e.j_H_i)
                    best = (e.weight, a, geo.compose(placed[b], b_H_a))
        if best is None:
            return placed
        placed[best[1]] = best[2]


def _jac(H: np.ndarray, pts: np.ndarray):
    """``proj(H pts)`` (M, 2) and its Jacobian (M, 2, 8) w.r.t. H's first 8 entries (row-major)."""
    x, y = pts[:, 0], pts[:, 1]
    w = H[2, 0] * x + H[2, 1] * y + 1.0
    u = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
    v = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    J = np.zeros((len(pts), 2, 8))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = x / w, y / w, 1 / w
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = x / w, y / w, 1 / w
    J[:, 0, 6], J[:, 0, 7] = -u * x / w, -u * y / w
    J[:, 1, 6], J[:, 1, 7] = -v * x / w, -v * y / w
    return np.stack([u, v], -1), J


def solve(start: dict[int, np.ndarray], edges: list[Edge], ref: int, iters: int = 30) -> dict[int, np.ndarray]:
    """Levenberg-Marquardt from ``start`` (``ref_H_k`` for every node); returns the adjusted ones."""
    nodes = [k for k in sorted(start) if k != ref]
    if not nodes or not edges:
        return dict(start)
    col = {k: 8 * n for n, k in enumerate(nodes)}
    s = max(max(np.abs(e.p).max(), np.abs(e.q).max()) for e in edges) or 1.0
    N, Ni = np.diag([1 / s, 1 / s, 1.0]), np.diag([s, s, 1.0])
    Hs = {k: geo.normalize(N @ H @ Ni) for k, H in start.items()}
    data = [(e, e.p / s, e.q / s) for e in edges]

    def residual(Hs, with_normal):
        """The residuals, and with ``with_normal`` the normal equations ``(J^T J, J^T r)``, summed
        pair by pair: a pair's rows touch only its two images' 8 columns each, so the Jacobian
        itself (rows: all the pairs' points) is never held."""
        rs = []
        A, g = np.zeros((8 * len(nodes), 8 * len(nodes))), np.zeros(8 * len(nodes))
        for e, p, q in data:
            ui, Ji = _jac(Hs[e.i], p)
            uj, Jj = _jac(Hs[e.j], q)
            r = (ui - uj).reshape(-1)
            rs.append(r)
            if with_normal:
                blocks = [(col[k], sign * Jk.reshape(-1, 8))
                          for k, sign, Jk in ((e.i, 1, Ji), (e.j, -1, Jj)) if k != ref]
                for a, Ja in blocks:
                    g[a:a + 8] += Ja.T @ r
                    for b, Jb in blocks:
                        A[a:a + 8, b:b + 8] += Ja.T @ Jb
        return np.concatenate(rs), ((A, g) if with_normal else None)

    lam = 1e-3
    r, (A, g) = residual(Hs, True)
    cost = float(r @ r)
    for _ in range(iters):
        step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
        trial = dict(Hs)
        for k in nodes:
            h = np.append(Hs[k].reshape(-1)[:8] + step[col[k]:col[k] + 8], 1.0)
            trial[k] = h.reshape(3, 3)
        r_t, _ = residual(trial, False)
        cost_t = float(r_t @ r_t)
        if cost_t < cost:
            done = cost - cost_t < 1e-12 * max(cost, 1e-30)
            Hs, cost, lam = trial, cost_t, lam / 3
            r, (A, g) = residual(Hs, True)
            if done:
                break
        else:
            lam *= 4
            if lam > 1e8:
                break
    return {k: geo.normalize(Ni @ H @ N) for k, H in Hs.items()}


def disagreement(Hs: dict[int, np.ndarray], e: Edge) -> float:
    """RMS distance, px of image j, between the pair's ``q`` and ``inv(ref_H_j) ref_H_i p``."""
    pred = geo.project(geo.compose(geo.invert(Hs[e.j]), Hs[e.i]), e.p)
    return float(np.sqrt(np.mean(np.sum((pred - e.q) ** 2, axis=1))))


def _connected(nodes: set, edges: list[Edge]) -> bool:
    seen, todo = set(), [next(iter(nodes))]
    while todo:
        k = todo.pop()
        if k in seen:
            continue
        seen.add(k)
        todo += [e.j if e.i == k else e.i for e in edges if k in (e.i, e.j)]
    return seen >= nodes


def adjust(edges: list[Edge], ref: int, max_px: float = MAX_DISAGREEMENT_PX):
    """Place every image connected to ``ref``, dropping pairs that contradict the rest.

    While some pair disagrees by more than ``max_px``, each pair that could go (the images stay
    connected without it) is left out in turn and the adjustment solved without it; the pair whose
    absence leaves the others agreeing best is dropped (among those that leave every other pair
    within ``max_px``, the least confident: on a single cycle any pair explains the contradiction).

    Returns:
        ``(ref_H, kept, dropped)``: ``{k: ref_H_k (3, 3)}`` for the images reached from ``ref``;
        the edges kept with their disagreement ``[(Edge, px)]``; the edges dropped ``[(Edge, px)]``
        (px: the pair against the adjustment made without it).
    """
    nodes = set(spanning_chain(edges, ref))
    kept = [e for e in edges if e.i in nodes and e.j in nodes]
    dropped = []
    while True:
        Hs = solve(spanning_chain(kept, ref), kept, ref)
        errs = [disagreement(Hs, e) for e in kept]
        if not errs or max(errs) <= max_px:
            return Hs, list(zip(kept, errs)), dropped
        best = None  # (others agree within max_px, -weight or worst other, index, the pair's own px)
        for k, e in enumerate(kept):
            rest = kept[:k] + kept[k + 1:]
            if not _connected(nodes, rest):
                continue
            H_rest = solve(spanning_chain(rest, ref), rest, ref)
            worst = max((disagreement(H_rest, o) for o in rest), default=0.0)
            key = (worst > max_px, e.weight if worst <= max_px else worst)
            if best is None or key < best[0]:
                best = (key, k, disagreement(H_rest, e))
        if best is None or best[2] <= max_px:
            return Hs, list(zip(kept, errs)), dropped
        dropped.append((kept[best[1]], best[2]))
        kept = kept[:best[1]] + kept[best[1] + 1:]
