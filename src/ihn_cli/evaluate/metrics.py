"""Corner-error metrics: the ACE of each pair and the summary of a set.

* **ACE** (average corner error) of one pair: the mean distance, in *target* pixels, between
  where the estimate and the truth send the four corners of the *source* image
  (:func:`ihn_cli.geometry.corner_error`). On real pairs it is computed at the images' full
  resolution.
* **Point error** of one pair (:func:`point_errors`): the mean distance, in target pixels, between
  where the estimate and the truth send given source points (the wide protocol's grid over the
  overlap, :func:`ihn_cli.evaluate.wide_protocol.overlap_points`).
* **Summary** of a set (:func:`summarize`): MACE (the mean ACE), median, p90 (numpy's linear
  interpolation), the fractions of pairs with ACE < 1 px and < 3 px, the number of failures and
  the time per pair.
* A **failure** (too few matches, no model found, a degenerate network estimate) is scored as
  the identity homography and counted, as in the papers' cumulative-error curves.
"""

from __future__ import annotations

import numpy as np

from .. import geometry as geo

__all__ = ["SOLVED_PX", "WRONG_PX", "corner_errors", "point_errors", "summarize", "head_to_head"]

#: :func:`head_to_head`'s thresholds, px: below the first a pair is solved, above the second wrong.
SOLVED_PX = 3.0
WRONG_PX = 10.0


def corner_errors(H_est, H_gt, src_wh) -> np.ndarray:
    """ACE of each pair.

    Args:
        H_est: ``(N, 3, 3)`` estimated ``tgt_H_src`` (a failure already replaced by the identity).
        H_gt: ``(N, 3, 3)`` ground truth.
        src_wh: one ``(w, h)`` for every pair, or a list of ``N`` of them (the source images' sizes).
    Returns:
        ``(N,)`` float64, target pixels.
    """
    H_est = np.asarray(H_est, np.float64).reshape(-1, 3, 3)
    H_gt = np.asarray(H_gt, np.float64).reshape(-1, 3, 3)
    if len(H_est) != len(H_gt):
        raise ValueError(f"{len(H_est)} estimates for {len(H_gt)} ground truths")
    sizes = [tuple(src_wh)] * len(H_est) if np.ndim(src_wh) == 1 else [tuple(s) for s in src_wh]
    out = np.empty(len(H_est), np.float64)
    for wh in set(sizes):  # one batched call per source size
        idx = [i for i, s in enumerate(sizes) if s == wh]
        w, h = wh
        out[idx] = geo.corner_error(H_est[idx], H_gt[idx], h, w)
    return out


def point_errors(H_est, H_gt, points) -> np.ndarray:
    """Point error of each pair.

    Args:
        H_est, H_gt: ``(N, 3, 3)`` estimated (a failure already the identity) and true ``tgt_H_src``.
        points: ``N`` arrays ``(K_i, 2)`` of source pixels.
    Returns:
        ``(N,)`` float64, target pixels.
    """
    H_est = np.asarray(H_est, np.float64).reshape(-1, 3, 3)
    H_gt = np.asarray(H_gt, np.float64).reshape(-1, 3, 3)
    if not len(H_est) == len(H_gt) == len(points):
        raise ValueError(f"{len(H_est)} estimates for {len(H_gt)} ground truths and {len(points)} point sets")
    with np.errstate(all="ignore"):
        out = np.array([float(np.linalg.norm(geo.project(a, p) - geo.project(b, p), axis=1).mean())
                        for a, b, p in zip(H_est, H_gt, points)], np.float64)
    return np.where(np.isfinite(out), out, np.inf)  # a point sent to the horizon: as far off as can be


def head_to_head(errors: dict, baselines) -> dict:
    """How each method fares against the others, pair by pair: an error below :data:`SOLVED_PX`
    solves a pair, one above :data:`WRONG_PX` is wrong.

    Args:
        errors: method name -> ``(N,)`` errors on the same pairs.
        baselines: the names among them that are baselines.
    Returns:
        method name -> ``{"over_10px": pairs it has wrong, "lost": pairs a baseline solves and this
        method does not, "missed": pairs it has wrong that some method solves}`` (counts).
    """
    solved, wrong = SOLVED_PX, WRONG_PX
    e = {k: np.asarray(v, np.float64) for k, v in errors.items()}
    n = len(next(iter(e.values())))
    by_baseline = np.min([e[b] for b in baselines], 0) if baselines else np.full(n, np.inf)
    by_any = np.min(list(e.values()), 0)
    return {k: {"over_10px": int(np.sum(v > wrong)),
                "lost": int(np.sum((by_baseline < solved) & ~(v < solved))),
                "missed": int(np.sum((by_any < solved) & (v > wrong)))} for k, v in e.items()}


def summarize(errors, failures: int = 0, seconds: float | None = None) -> dict:
    """Summary statistics of a list of ACEs.

    Args:
        errors: ``(N,)`` ACE per pair, px (failures included, scored as the identity).
        failures: how many of them were failures.
        seconds: total time spent on the ``N`` pairs, or None.
    Returns:
        ``{"n", "mace", "median", "p90", "under_1px", "under_3px", "failures", "ms_per_pair"}``;
        the fractions count ACE strictly below the threshold; p90 is numpy's linearly
        interpolated 90th percentile; ``ms_per_pair`` is None without ``seconds``.
    """
    e = np.asarray(errors, np.float64).ravel()
    if e.size == 0:
        raise ValueError("no errors to summarize")
    return {
        "n": int(e.size),
        "mace": float(e.mean()),
        "median": float(np.median(e)),
        "p90": float(np.percentile(e, 90)),
        "under_1px": float(np.mean(e < 1.0)),
        "under_3px": float(np.mean(e < 3.0)),
        "failures": int(failures),
        "ms_per_pair": None if seconds is None else float(seconds) * 1000.0 / e.size,
    }
