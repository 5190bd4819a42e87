"""Evaluation: corner-error metrics, the classical baselines, pair sets, timing, and the ACE plot.

Used by ``ihn compare`` (accuracy of several methods on the same pairs) and ``ihn bench``
(speed), and usable on its own. Conventions are :mod:`ihn_cli.geometry`'s: a homography is
``tgt_H_src`` (a source pixel ``(x, y, 1)`` to the target pixel it shows), pixel centres at
integer coordinates (OpenCV's frame, so OpenCV keypoints need no shift), images are numpy
arrays ``(h, w[, c])`` in RGB order (uint8, uint16 or float in [0, 1]).

One module per job; every public name is re-exported here (``ihn_cli.evaluate.X``):

* :mod:`.metrics`: the ACE of each pair and the summary of a set.
* :mod:`.baselines`: SIFT/ORB + RANSAC, SIFT + MAGSAC++.
* :mod:`.pairs`: synthetic pairs (the paper's protocol), full-resolution pairs, real pairs from a list file.
* :mod:`.fullres_protocol`: the full-resolution pairs themselves (``ihn compare --protocol fullres``).
* :mod:`.methods`: methods by name (``ihn-1s+ecc``, ``sift``), run and scored on the same pairs.
* :mod:`.timing`: latency, the network's stage split, peak memory (``ihn bench``).
* :mod:`.plot`: the cumulative ACE plot.

Ground-truth homography files are read by :mod:`ihn_cli.homography_files` (shared with ``ihn warp``).
"""

from __future__ import annotations

from ..homography_files import read_homography
from .baselines import (
    BASELINE_LABELS,
    BASELINES,
    MIN_MATCHES,
    ORB_FEATURES,
    RANSAC_CONFIDENCE,
    RANSAC_MAX_ITERS,
    RANSAC_REPROJ_PX,
    RATIO,
    orb_ransac,
    sift_magsac,
    sift_ransac,
)
from .methods import (
    BASE_PIPELINE,
    METHOD_SUFFIXES,
    Method,
    evaluate_methods,
    resolve_method,
    resolve_methods,
    run_method,
)
from .fullres_protocol import CROP, MOTION, fullres_pairs, make_fullres_pair, pairs_of_size
from .metrics import corner_errors, summarize
from .pairs import PairSet, bench_images, fullres_pair_set, random_texture, read_gt_list, synthetic_pairs
from .plot import PALETTE, render_cdf, write_cdf_plot
from .timing import latency_stats, peak_memory, reset_peak_memory, run_bench, run_fullres_bench, stage_split

__all__ = [
    "RATIO",
    "RANSAC_REPROJ_PX",
    "RANSAC_MAX_ITERS",
    "RANSAC_CONFIDENCE",
    "ORB_FEATURES",
    "MIN_MATCHES",
    "BASELINES",
    "BASELINE_LABELS",
    "PairSet",
    "Method",
    "METHOD_SUFFIXES",
    "BASE_PIPELINE",
    "corner_errors",
    "summarize",
    "sift_ransac",
    "orb_ransac",
    "sift_magsac",
    "random_texture",
    "bench_images",
    "synthetic_pairs",
    "fullres_pair_set",
    "MOTION",
    "CROP",
    "make_fullres_pair",
    "fullres_pairs",
    "pairs_of_size",
    "read_homography",
    "read_gt_list",
    "resolve_method",
    "resolve_methods",
    "run_method",
    "evaluate_methods",
    "latency_stats",
    "stage_split",
    "peak_memory",
    "reset_peak_memory",
    "run_bench",
    "run_fullres_bench",
    "PALETTE",
    "render_cdf",
    "write_cdf_plot",
]
