"""The full-resolution refinement's driver: coarse to fine over a pyramid, then the last polish,
with a guard (:func:`refine_fullres`).

The network sees both images at 128 x 128, so its answer is only as precise as that frame. This
stage takes an estimate (the network's) to the precision of the images' own pixels, coarse to
fine over a pyramid (1/4 -> 1/2 -> 1 of the working size, fewer levels for small images); at each
level:

1. the source is warped into the target's frame with the current estimate;
2. the target's most textured cells are chosen (:mod:`.cells`);
3. each is searched for in the warped source within ``+-radius`` px (:mod:`.matching`);
4. one robust fit of the shifts (:mod:`.fit`) gives the residual homography ``D``, composed onto
   the estimate. The finest level runs again, with a smaller radius, until its update moves no
   corner by more than :data:`CONVERGED_PX`;

then :func:`ihn_cli.fullres.polishing.polish` (Gauss-Newton over all the pixels of the inlier
cells) gives the last fraction of a pixel.

A guard keeps the starting estimate when the stage finds too few cells or inliers, gives a
degenerate warp, moves the overlap too far, or lowers the photometric agreement
(:mod:`.scoring`, on the inlier cells at the working size); the result says which (``status``,
``detail``). The finest level's statistics (cells matched, inliers, their share, the inliers'
residual) are in the result, as evidence of how well the answer is supported.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry as geo
from ..prepared import PreparedPair, begin
from ..refine import RefineResult
from . import matching, scoring  # called through their modules, so that a test may replace them
from .cells import COARSE_PATCH, MAX_PATCHES, PATCH, choose_cells, prefilter, sample, scaled, texture, wh
from .fit import FIT_THRESHOLD_PX, enough_support, fit
from .polishing import polish

__all__ = ["MAX_SIDE", "MIN_LEVEL_SIDE", "START_ERROR_MODEL_PX", "FINE_RADIUS", "LAST_RADIUS", "CONVERGED_PX",
           "MAX_EXTRA_RUNS", "MAX_SHIFT_MODEL_PX", "FullresResult", "level_factors", "pyramid_level", "agreement_of",
           "two_way_agreement_of", "refine_fullres"]


#: Largest long side, px, at which the stage works; bigger images are shrunk (area averaging).
MAX_SIDE = 4096
#: The coarsest level's long side stays at least this (and the pyramid has at most three levels).
MIN_LEVEL_SIDE = 200
#: The start's expected worst corner error, px of the network's 128 frame: the coarsest level's
#: search radius covers it.
START_ERROR_MODEL_PX = 4.0
#: Search radius, px, at the levels after the coarsest, and at the finest level's second run.
FINE_RADIUS = 3
LAST_RADIUS = 2
#: The finest level runs again (at most MAX_EXTRA_RUNS times) while its last update moved a corner
#: by more than CONVERGED_PX px of the working size.
CONVERGED_PX = 0.05
MAX_EXTRA_RUNS = 4
#: Divergence limit: the overlap (:func:`ihn_cli.geometry.overlap_shift`) may move at most this
#: far from the start, px of the 128 frame.
MAX_SHIFT_MODEL_PX = 8.0


@dataclass
class FullresResult(RefineResult):
    """What :func:`refine_fullres` did: a :class:`ihn_cli.refine.RefineResult` with the fit's evidence.

    Attributes:
        tgt_H_src: ``(3, 3)`` float64, the refined estimate, or the start when it was not kept.
        refined: whether the refined estimate was kept.
        status: ``"ok"`` (kept); ``"failed"`` (too few textured cells, matches or inliers, or a
            degenerate fit); ``"diverged"`` (the overlap moved more than the limit:
            :func:`ihn_cli.geometry.overlap_shift`); ``"worse"``
            (the photometric agreement went down).
        detail: one line that says why, for logs.
        ncc_before, ncc_after: NCC on the overlap at the working size, at the start and at the
            refined estimate (None where not computed).
        shift_px: how far the overlap moved from the start, target pixels (None where not computed).
        patches: cells matched at the last level run; inliers: those the fit kept;
        inlier_fraction: ``inliers / patches``; residual_px: the inliers' RMS distance to the
            fit, target pixels (None without a fit).
        levels: pyramid levels run; elapsed_ms: wall time.
        start: the start of the answer: ``"given"`` (the estimate passed in), or one of
            :func:`ihn_cli.fullres.restart.refine_or_restart`'s other candidates.
    """

    patches: int = 0
    inliers: int = 0
    inlier_fraction: float = 0.0
    residual_px: float | None = None
    start: str = "given"

    def stats(self) -> dict:
        """The finest level's evidence, JSON-able: patches, inliers, inlier_fraction, residual_px."""
        return {"patches": int(self.patches), "inliers": int(self.inliers),
                "inlier_fraction": float(self.inlier_fraction),
                "residual_px": None if self.residual_px is None else float(self.residual_px)}


def level_factors(long_side: int, min_level_side: int = MIN_LEVEL_SIDE, max_levels: int = 3) -> list[float]:
    """Pyramid scale factors, coarse to fine: halvings while the level's long side stays
    >= ``min_level_side``, at most ``max_levels`` levels; always ends with 1.0."""
    factors = [1.0]
    while len(factors) < max_levels and long_side * factors[0] / 2 >= min_level_side:
        factors.insert(0, factors[0] / 2)
    return factors


def schedule(factors: list[float], tgt_long_side: int, start_error_px: float) -> list[tuple[float, int]]:
    """The planned runs ``(factor, search radius px)``, coarse to fine: one per level of ``factors``
    (:func:`level_factors`), the coarsest searching far enough for a start ``start_error_px`` off
    (px of the 128 frame; at least :data:`FINE_RADIUS`), the others :data:`FINE_RADIUS`; then the
    working size again at :data:`LAST_RADIUS`. ``tgt_long_side``: the target's at the working size."""
    side = tgt_long_side * factors[0]
    first = max(FINE_RADIUS, int(np.ceil(start_error_px * side / 128.0)))
    return [(factors[0], first)] + [(f, FINE_RADIUS) for f in factors[1:]] + [(1.0, LAST_RADIUS)]


@dataclass
class _Level:
    """One level of the pyramid: its scale factor from the working size, both images prefiltered,
    the cells' side, the target's texture (:func:`ihn_cli.fullres.cells.texture`)."""

    factor: float
    src: np.ndarray
    tgt: np.ndarray
    cell: int
    texture: np.ndarray


@dataclass
class _Run:
    """What one run found: the new estimate (images' own pixels; None where the run gave none, and
    ``why`` says why), the evidence (:meth:`FullresResult.stats`' keys), the inliers' centres."""

    H: np.ndarray | None
    stats: dict
    support: np.ndarray | None = None
    why: str = ""


def _run(lv: _Level, H, radius: int, src_wh, tgt_wh, max_patches: int, unique: bool = False) -> _Run:
    """One run at one level: the cells of the source warped by ``H`` matched in the target within
    ``radius`` px (only cells with a unique peak where ``unique``), one robust fit, composed onto
    ``H`` (:func:`ihn_cli.fullres.fit.fit`)."""
    s, t = lv.src, lv.tgt
    Hl = geo.resize_H(H, src_wh, wh(s), tgt_wh, wh(t))
    src_H_tgt = geo.invert(Hl)
    cells = choose_cells(lv.texture, lv.cell, radius, wh(t), wh(s), src_H_tgt, max_patches)
    centres, shifts, weights = matching.match_patches(sample(s, src_H_tgt, cells, lv.cell), t, cells, radius,
                                                      unique=unique)
    stats = {"patches": len(centres), "inliers": 0, "inlier_fraction": 0.0, "residual_px": None}
    D, inl = fit(centres, shifts, weights, FIT_THRESHOLD_PX)
    n_in = 0 if D is None else int(inl.sum())
    if D is not None:
        res = np.linalg.norm(geo.project(D, centres[inl]) - (centres[inl] + shifts[inl]), axis=1)
        stats.update(inliers=n_in, inlier_fraction=n_in / len(centres),
                     residual_px=float(np.sqrt(np.mean(res ** 2))) * tgt_wh[0] / wh(t)[0])
    if D is None or not enough_support(n_in, len(centres)):
        why = "too few matched cells" if D is None else f"too few inliers ({n_in} of {len(centres)} matched cells)"
        return _Run(None, stats, why=f"{why} at 1/{round(1 / lv.factor)}; {len(cells)} textured cells "
                    "in the overlap")
    H_new = geo.resize_H(geo.compose(D, Hl), wh(s), src_wh, wh(t), tgt_wh)
    if not geo.is_proper(H_new, src_wh):
        return _Run(None, stats, why="the fit gave a degenerate warp")
    return _Run(H_new, stats, centres[inl])


def pyramid_level(prepared: PreparedPair, max_side: int, factor: float, patch: int) -> _Level:
    """The level ``factor`` of the working copies at ``max_side``, with cells of ``patch`` px at
    the working size (:data:`COARSE_PATCH` at the coarser levels), made once per pair."""
    def make():
        s, t = (prefilter(g if factor == 1.0 else cv2.resize(g, scaled(g, factor), interpolation=cv2.INTER_AREA))
                for g in prepared.gray(max_side))
        cell = patch if factor == 1.0 else COARSE_PATCH
        return _Level(factor, s, t, cell, texture(t, cell))

    return prepared.made(("fullres level", max_side, factor, patch), make)


def agreement_of(prepared: PreparedPair, max_side: int = MAX_SIDE):
    """:func:`ihn_cli.fullres.scoring.agreement` of the working copies at ``max_side``, for any
    estimate between the images' own pixels: ``score(tgt_H_src) -> float``; the finest level's
    prefiltered images and cells, made once per pair. The one score of the stage's last guard and
    of the choice among candidates."""
    def make():
        lv = pyramid_level(prepared, max_side, 1.0, PATCH)
        centres = scoring.agreement_centres(lv.tgt, lv.texture, PATCH, MAX_PATCHES)
        src_wh, tgt_wh = prepared.src_wh, prepared.tgt_wh
        return lambda H: scoring.cell_agreement(lv.src, lv.tgt, geo.resize_H(H, src_wh, wh(lv.src), tgt_wh, wh(lv.tgt)),
                                                centres, PATCH)

    return prepared.made(("agreement", max_side), make)


def two_way_agreement_of(prepared: PreparedPair, max_side: int = MAX_SIDE):
    """:func:`agreement_of` both ways: ``score(tgt_H_src) -> float``, the mean of the agreement on
    the target's most textured cells and that on the source's (the target seen through
    ``src_H_tgt``). Where one image shows a small part of the other (a zoom), the right answer
    covers few of that one's cells, all of the other's."""
    def make():
        lv = pyramid_level(prepared, max_side, 1.0, PATCH)
        src_centres = scoring.agreement_centres(lv.src, texture(lv.src, PATCH), PATCH, MAX_PATCHES)
        src_wh, tgt_wh = prepared.src_wh, prepared.tgt_wh
        forward = agreement_of(prepared, max_side)

        def score(H):
            back = geo.invert(geo.resize_H(H, src_wh, wh(lv.src), tgt_wh, wh(lv.tgt)))
            return 0.5 * (forward(H) + scoring.cell_agreement(lv.tgt, lv.src, back, src_centres, PATCH))

        return score

    return prepared.made(("two-way agreement", max_side), make)


def refine_fullres(src_img, tgt_img, tgt_H_src, *, max_side: int = MAX_SIDE, patch: int | None = None,
                   max_patches: int | None = None, max_shift_px: float | None = None,
                   start_error_px: float | None = None, ncc_tolerance: float = 0.0,
                   prepared: PreparedPair | None = None) -> FullresResult:
    """Refine ``tgt_H_src`` at the images' own resolution (see the module's docstring), with a guard.

    Args:
        src_img, tgt_img: the images at their own size (any layout ``to_rgb_float`` takes, or
            ``(h, w)`` float32 gray in [0, 1]).
        tgt_H_src: ``(3, 3)`` the start, in the images' own pixels.
        max_side: long-side cap of the working copies.
        patch, max_patches: cell side (px at each level) and how many cells at most per level.
        max_shift_px: the divergence limit, target pixels; None = :data:`MAX_SHIFT_MODEL_PX`
            scaled from 128 to the target's long side.
        start_error_px: the start's expected worst corner error, px of the network's 128 frame,
            which the coarsest level's search covers; None = :data:`START_ERROR_MODEL_PX`.
        ncc_tolerance: the guard keeps the start only when the cell agreement goes down by more
            than this (0 = any drop).
        prepared: the :class:`ihn_cli.prepared.PreparedPair` of these images, whose working
            copies, pyramid and agreement cells other runs share (None: made here).
    Returns:
        a :class:`FullresResult`; its ``tgt_H_src`` is the start whenever ``refined`` is False.
    """
    patch = PATCH if patch is None else int(patch)
    max_patches = MAX_PATCHES if max_patches is None else int(max_patches)
    prep = PreparedPair.of(src_img, tgt_img, prepared)
    run0 = begin(prep, tgt_H_src, max_side=max_side, max_shift_px=max_shift_px, max_shift_model_px=MAX_SHIFT_MODEL_PX,
                 what="full-resolution refinement", result_type=FullresResult)
    H0, src_wh, tgt_wh, src_g, tgt_g = run0.H0, run0.src_wh, run0.tgt_wh, run0.src_g, run0.tgt_g
    start_error_px = START_ERROR_MODEL_PX if start_error_px is None else float(start_error_px)
    wide_search = start_error_px > START_ERROR_MODEL_PX

    def done(H, refined, status, detail, stats=None, **kw):
        return run0.done(H, refined, status, detail, **(stats or {}), **kw)

    if not geo.is_proper(H0, src_wh):
        return done(H0, False, "failed", "the start is not a usable homography")
    factors = level_factors(max(src_g.shape + tgt_g.shape), MIN_LEVEL_SIDE)
    level = lambda f: pyramid_level(prep, max_side, f, patch)

    # The planned runs, then the working size again while its last update still moves a corner:
    # NCC's subpixel peak is least biased near a zero shift, so the answer converges where the
    # residual shifts vanish. A planned run without support is skipped (the finer levels may have
    # it) unless it is the last planned one, whose failure refuses the refinement; a repeat without
    # support ends the runs, the one before it standing.
    plan = schedule(factors, max(tgt_g.shape), start_error_px)
    repeats = [plan[-1]] * MAX_EXTRA_RUNS
    converged_px = CONVERGED_PX * tgt_wh[0] / tgt_g.shape[1]
    H, kept, step = H0, None, np.inf
    for k, (f, radius) in enumerate(plan + repeats):
        repeat = k >= len(plan)
        if repeat and step <= converged_px:
            break
        # A search wider than the first refinement's starts from a doubtful estimate: its first run
        # counts only cells with a unique peak, so that a repetitive pattern cannot make a wrong
        # period look sure.
        run = _run(level(f), H, radius, src_wh, tgt_wh, max_patches, unique=k == 0 and wide_search)
        if run.H is None:
            if repeat:
                break
            if k == len(plan) - 1:
                return done(H0, False, "failed", run.why, run.stats, levels=len(factors))
            continue
        step, H, kept = geo.corner_shift(H, run.H, src_wh), run.H, run
    stats, support = kept.stats, kept.support  # the last run is at the working size: target pixels

    # The last step: the estimate moved to the best photometric agreement of the inlier cells, all
    # their pixels at once; kept only where neither that agreement nor the one on the target's
    # textured cells (:func:`agreement`: a few inlier cells must not pull the rest off) goes down.
    lv = level(1.0)
    s, t = lv.src, lv.tgt
    to_work = lambda H_: geo.resize_H(H_, src_wh, wh(s), tgt_wh, wh(t))  # noqa: E731
    on_support = lambda H_: scoring.cell_agreement(s, t, to_work(H_), support, patch)  # noqa: E731
    after = on_support(H)  # the answer's agreement on the inlier cells, which the guard checks below
    cells = np.round(support - 0.5 * (patch - 1)).astype(int)
    H_polished = polish(s, t, to_work(H), cells, patch)
    if H_polished is not None:
        H_polished = geo.resize_H(H_polished, wh(s), src_wh, wh(t), tgt_wh)
        polished = on_support(H_polished)
        if polished >= after:
            on_texture = agreement_of(prep, max_side)
            if on_texture(H_polished) >= on_texture(H):
                H, after = H_polished, polished
    shift = geo.overlap_shift(H0, H, src_wh, tgt_wh)
    if shift > run0.max_shift_px:
        why = f"the overlap moved {shift:.1f} px (limit {run0.max_shift_px:.1f} px)"
        return done(H0, False, "diverged", why, stats,
                    shift_px=shift, levels=len(factors))
    # The guard's photometric check, where the static scene has texture: the inlier cells of the
    # last run (things that moved are outliers there, so they cannot vote for a worse answer).
    before = on_support(H0)
    if after < before - ncc_tolerance:
        return done(H0, False, "worse", f"agreement went down (cell ncc {before:.4f} -> {after:.4f})", stats,
                    ncc_before=before, ncc_after=after, shift_px=shift, levels=len(factors))
    return done(H, True, "ok", f"cell ncc {before:.4f} -> {after:.4f}, {stats['inliers']} of {stats['patches']} "
                f"cells inliers, the overlap moved up to {shift:.2f} px", stats, ncc_before=before, ncc_after=after,
                shift_px=shift, levels=len(factors))
