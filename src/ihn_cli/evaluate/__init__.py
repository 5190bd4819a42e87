"""Evaluation: corner-error metrics, the classical baselines, pair sets, timing, and the ACE plot.

Used by ``ihn compare`` (accuracy of several methods on the same pairs) and ``ihn bench``
(speed), and usable on its own. Conventions are :mod:`ihn_cli.geometry`'s: a homography is
``tgt_H_src`` (a source pixel ``(x, y, 1)`` to the target pixel it shows), pixel centres at
integer coordinates (OpenCV's frame, so OpenCV keypoints need no shift), images are numpy
arrays ``(h, w[, c])`` in RGB order (uint8, uint16 or float in [0, 1]).

One module per job; every public name is re-exported here (``ihn_cli.evaluate.X``):

* :mod:`.metrics`: the ACE of each pair and the summary of a set.
* :mod:`.baselines`: SIFT/ORB + RANSAC, SIFT + MAGSAC++, ASIFT + MAGSAC++.
* :mod:`.pairs`: synthetic pairs (the paper's protocol), full-resolution and wide-baseline pairs, real pairs
  from a list file.
* :mod:`.fullres_protocol`: the full-resolution pairs themselves (``ihn compare --protocol fullres``).
* :mod:`.wide_protocol`: the wide-baseline pairs (``ihn compare --protocol wide``).
* :mod:`.methods`: methods by name (``ihn-1s+ecc``, ``sift``), run and scored on the same pairs.
* :mod:`.timing`: latency, the network's stage split, peak memory, the refinement's and the whole
  default pipeline's time (``ihn bench``).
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
    asift_magsac,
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
from .metrics import SOLVED_PX, WRONG_PX, corner_errors, head_to_head, point_errors, summarize
from .pairs import (PairSet, bench_images, fullres_pair_set, random_texture, read_gt_list, read_photos, synthetic_pairs,
                    wide_pair_set)
from .wide_protocol import make_wide_pair, overlap_points, overlap_shares, wide_pairs, wide_pairs_of_size
from .plot import PALETTE, render_cdf, write_cdf_plot
from .timing import (latency_stats, peak_memory, reset_peak_memory, run_bench, run_fullres_bench, run_pipeline_bench,
                     stage_split)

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
    "point_errors",
    "summarize",
    "head_to_head",
    "SOLVED_PX",
    "WRONG_PX",
    "sift_ransac",
    "orb_ransac",
    "sift_magsac",
    "asift_magsac",
    "random_texture",
    "bench_images",
    "synthetic_pairs",
    "fullres_pair_set",
    "MOTION",
    "CROP",
    "make_fullres_pair",
    "fullres_pairs",
    "pairs_of_size",
    "wide_pair_set",
    "make_wide_pair",
    "wide_pairs",
    "wide_pairs_of_size",
    "read_photos",
    "overlap_points",
    "overlap_shares",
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
    "run_pipeline_bench",
    "PALETTE",
    "render_cdf",
    "write_cdf_plot",
]
