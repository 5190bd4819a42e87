"""Full-resolution refinement: patch shifts by subpixel NCC, one robust fit of the homography, a
last polish, and restarts from other starts for doubtful answers (what ``--refine fullres`` runs).

One stage per module:

* :mod:`.cells`: the target's most textured cells, their crops, the source sampled at them;
* :mod:`.matching`: each cell searched for by NCC, its peak to subpixel (:func:`match_patches`);
* :mod:`.fit`: the shifts -> one residual homography by MAGSAC++ and weighted least squares;
* :mod:`.polishing`: Gauss-Newton on all the inlier cells' pixels (:func:`polish`);
* :mod:`.scoring`: the photometric agreement the guard and the choice use (:func:`agreement`; the
  choice's looks both ways, :func:`ihn_cli.fullres.coarse_to_fine.two_way_agreement_of`);
* :mod:`.coarse_to_fine`: the driver over a pyramid, with its guard (:func:`refine_fullres`);
* :mod:`.starts`: the other starts (feature estimates, the source turned and zoomed);
* :mod:`.restart`: the candidates from them, tier by tier, and the one choice among them
  (:func:`refine_or_restart`).

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from .cells import MAX_PATCHES, PATCH, median, percentile
from .coarse_to_fine import (MAX_SIDE, START_ERROR_MODEL_PX, FullresResult, agreement_of, level_factors,
                             refine_fullres)
from .fit import MIN_INLIER_FRACTION, MIN_INLIERS
from .matching import MIN_PATCH_NCC, match_patches
from .polishing import polish
from .restart import SURE_INLIER_FRACTION, dense_feature_start, refine_or_restart
from .scoring import agreement, cell_agreement

__all__ = [
    "MAX_SIDE",
    "PATCH",
    "MAX_PATCHES",
    "MIN_PATCH_NCC",
    "MIN_INLIERS",
    "MIN_INLIER_FRACTION",
    "START_ERROR_MODEL_PX",
    "SURE_INLIER_FRACTION",
    "FullresResult",
    "level_factors",
    "match_patches",
    "refine_fullres",
    "refine_or_restart",
    "agreement_of",
    "dense_feature_start",
    "agreement",
    "cell_agreement",
    "polish",
    "percentile",
    "median",
]
