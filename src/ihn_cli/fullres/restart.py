"""The candidates for one pair's answer and the one choice among them (what ``--refine fullres``
and ``--refine best`` run).

:func:`refine_or_restart` refines the given start (the network's answer) with
:func:`ihn_cli.fullres.coarse_to_fine.refine_fullres`; that answer stands when it is *sure*
(:func:`sure`: kept, with most of its cells inliers). Otherwise more starts are tried, cheap ones
first, a tier at a time, until one of them gives a sure answer (:data:`TIERS`):

1. ``restarts``: the given start with a wider search, SIFT + RANSAC, denser SIFT + MAGSAC++, and
   each feature start after one network pass (``features+network``);
2. ``turns``: the network from the source turned by quarter turns and zoomed by 1/2 and 2
   (:func:`ihn_cli.fullres.starts.turn_zoom_starts`, one network forward for all of them); the
   :data:`TURNS_REFINED` that agree best are refined and are candidates where the stage keeps them;
3. ``late``: affine-covariant SIFT + MAGSAC++ (:func:`ihn_cli.fullres.starts.affine_feature_start`),
   for strong tilt;
4. ``placed``: where one image is a magnified detail of the other, a low-resolution copy of each
   shrunk and turned and placed where it best correlates with the other
   (:func:`ihn_cli.fullres.placement.placement_starts`), each placement and the network's
   :data:`TURNS_REFINED` best answers from them (one forward).

Every start that is a proper homography is a candidate, refined where the stage keeps it,
unrefined otherwise (those of the turns and the placements only where refined: :data:`GUESS_TIERS`); one photometric score common
to all (:func:`ihn_cli.fullres.coarse_to_fine.two_way_agreement_of`: the mean NCC on one fixed set
of the target's cells and one of the source's) chooses among them (:func:`choose`). With ``ecc``
(``--refine best``), ECC then polishes the chosen answer on small images (:data:`ECC_MAX_SIDE`),
its answer kept where the images' fine detail agrees at least as well and the score holds.

Conventions are :mod:`ihn_cli.geometry`'s: ``tgt_H_src`` maps a source pixel ``(x, y, 1)`` to the
target pixel that shows it; pixel centres at integer coordinates; sizes ``(w, h)``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from .. import geometry as geo
from ..photometric import highpass, ncc
from ..prepared import PreparedPair
from . import starts as S
from .coarse_to_fine import MAX_SHIFT_MODEL_PX, MAX_SIDE, FullresResult, refine_fullres, two_way_agreement_of
from .placement import placement_starts
from .starts import dense_feature_start

__all__ = [
    "ECC_AGREEMENT_TOLERANCE",
    "ECC_FINE_TOLERANCE",
    "ECC_MAX_SHIFT_MODEL_PX",
    "ECC_MAX_SIDE",
    "ECC_NCC_TOLERANCE",
    "FINE_SIGMA_PX",
    "GUESS_TIERS",
    "NEAR_MODEL_PX",
    "RETRY_MAX_SHIFT_MODEL_PX",
    "RETRY_START_ERROR_MODEL_PX",
    "STARTS",
    "SURE_INLIER_FRACTION",
    "TIERS",
    "TURNS_REFINED",
    "UNREFINED_MARGIN",
    "Candidate",
    "choose",
    "dense_feature_start",
    "refine_or_restart",
    "sure",
]

#: An answer is *sure* when the stage kept it with at least this share of its cells inliers: no
#: further start is tried. The retries search START/SHIFT px of the 128 frame.
SURE_INLIER_FRACTION = 0.5
RETRY_START_ERROR_MODEL_PX = 8.0
RETRY_MAX_SHIFT_MODEL_PX = 32.0
#: The first tier's starts, in order (the given one again with the wider search, then the feature
#: starts); with a network, each feature start after one network pass too (``NAME+network``).
STARTS = ("given-wide", "features", "features-dense")
#: The tiers of starts after a doubtful first answer, cheap first (see the module's docstring).
TIERS = ("restarts", "turns", "late", "placed")
#: Of the network's answers from the turned and zoomed source, this many (those with the highest
#: agreement) are refined; each is a candidate where the stage keeps it (of so many guesses, one
#: agrees by chance with a few textured cells better than the network's answer does).
TURNS_REFINED = 3
#: The tiers of many guesses (the turned and zoomed source, the placements): their starts are
#: candidates only where the stage keeps them, for the same reason.
GUESS_TIERS = ("turns", "placed")
#: ECC refines the chosen answer where both images are at most ECC_MAX_SIDE px: there the stage's
#: 16 px cells are few (a few dozen textured on a 128 px image) and its fit of eight parameters
#: rests on them, while ECC fits every pixel; on larger images the stage's fit is well determined,
#: and ECC's cost grows with the pixels. ECC polishes, it does not search: its answer is kept where
#: its own guard keeps it (ECC_NCC_TOLERANCE; the overlap moved at most ECC_MAX_SHIFT_MODEL_PX px of
#: the 128 frame), the fine agreement (:func:`fine_agreement`) does not go down by more than
#: ECC_FINE_TOLERANCE and the candidates' agreement by more than ECC_AGREEMENT_TOLERANCE. The fine
#: agreement decides because, that near the answer, the candidates' agreement no longer tells two
#: estimates apart (the stage's last step maximises it on its own cells) and ECC's own NCC favours
#: ECC, pulled by lighting that varies across the image and things that moved; an NCC of the
#: high-passed images over every pixel is neither method's objective and ignores slow lighting.
ECC_MAX_SIDE = 256
ECC_NCC_TOLERANCE = 1e-3
ECC_MAX_SHIFT_MODEL_PX = 2.0
ECC_FINE_TOLERANCE = 1e-3
ECC_AGREEMENT_TOLERANCE = 0.02
#: The fine agreement's high-pass: the image minus its Gaussian blur of this sigma, px.
FINE_SIGMA_PX = 1.0
#: A start the refinement did not keep wins over the trusted candidate (the best refined one; the
#: given start where none was refined) only when its agreement (a mean NCC) is at least this much
#: above it: between estimates that are all about right the agreement differs by a few hundredths
#: where the image has few textured cells (a 128 x 128 pair), while a start far off agrees by
#: tenths less than one near the answer. Where none was refined, that applies only to a start
#: near the given one (:data:`NEAR_MODEL_PX`): one far from it is another answer, not the same
#: one measured again, and the higher agreement tells the two apart.
UNREFINED_MARGIN = 0.1
#: How near (:func:`ihn_cli.geometry.overlap_shift`) a start is to the given one for the margin to
#: apply where none was refined, px of the 128 frame: the refinement's own divergence limit, how
#: far it may move an answer.
NEAR_MODEL_PX = MAX_SHIFT_MODEL_PX


@dataclass
class Candidate:
    """One answer :func:`refine_or_restart` may return: ``result`` (its ``tgt_H_src`` the refined
    estimate, or the start where ``result.refined`` is False), from the start ``name``, and its
    agreement (:func:`ihn_cli.fullres.coarse_to_fine.two_way_agreement_of`)."""

    name: str
    result: FullresResult
    agreement: float


def sure(result: FullresResult) -> bool:
    """Whether the stage kept ``result`` with at least :data:`SURE_INLIER_FRACTION` of its cells inliers."""
    return bool(result.refined and result.inlier_fraction >= SURE_INLIER_FRACTION)


def from_given(start: str | None) -> bool:
    """Whether an answer's ``start`` is the given estimate's (refined or not, with the wider search,
    or then by ECC), or None (no refinement): no other candidate answered."""
    return start is None or start.split("+")[0] in ("given", "given-wide")


def choose(candidates: list[Candidate], src_wh, tgt_wh) -> tuple[Candidate, str]:
    """The answer among ``candidates`` (the first is the given start's; images of ``src_wh``,
    ``tgt_wh``) and why: the *trusted* one, the refined candidate with the highest agreement, or
    the given start when none was refined; instead, the unrefined candidate with the highest
    agreement where that is at least :data:`UNREFINED_MARGIN` above the trusted one's or, none
    refined, above it and far from it (:data:`NEAR_MODEL_PX`). Ties go to the earlier candidate."""
    refined = [c for c in candidates if c.result.refined]
    trusted = max(refined or candidates[:1], key=lambda c: c.agreement)  # max: the first of equals
    others = [c for c in candidates if not c.result.refined and c is not trusted]
    best_other = max(others, key=lambda c: c.agreement, default=None)
    if best_other is None or not best_other.agreement > trusted.agreement:
        return trusted, "the best refined candidate" if refined else "no other candidate agrees better"
    if not np.isfinite(trusted.agreement):
        return best_other, "unrefined; the given start is not a proper homography"
    gain = best_other.agreement - trusted.agreement
    if gain >= UNREFINED_MARGIN:
        than = f"the best refined candidate, {trusted.name}" if refined else "the given start"
        return best_other, f"unrefined, {gain:.4f} above {than}"
    near_px = NEAR_MODEL_PX * max(tgt_wh) / 128.0
    apart = geo.overlap_shift(trusted.result.tgt_H_src, best_other.result.tgt_H_src, src_wh, tgt_wh)
    if refined or apart <= near_px:
        return trusted, "the best refined candidate" if refined else "no other candidate clearly better"
    return best_other, f"unrefined, {gain:.4f} above the given start and {apart:.0f} px from it; none refined"


def _tier_starts(tier: str, prep: PreparedPair, tgt_H_src, network, score) -> list[tuple[str, np.ndarray | None]]:
    """The starts of one tier, ``(name, tgt_H_src or None)``."""
    if tier == "restarts":
        found = [("given-wide", tgt_H_src), ("features", S.feature_start(prep)),
                 ("features-dense", S.dense_feature_start(prep.src_img, prep.tgt_img, prepared=prep))]
        if network is None:
            return found
        feats = [(name, H) for name, H in found if H is not None and name != "given-wide"]
        return found + [(f"{name}+network", H) for (name, _), H in zip(feats, network([H for _, H in feats]))]
    if tier == "turns":
        return [] if network is None else _best_network_answers(S.turn_zoom_starts(prep.src_wh, prep.tgt_wh),
                                                                prep, network, score)
    if tier == "placed":
        placed = placement_starts(prep)
        return placed if network is None else placed + _best_network_answers(placed, prep, network, score)
    return [("asift", S.affine_feature_start(prep))]


def _best_network_answers(guesses, prep: PreparedPair, network, score) -> list[tuple[str, np.ndarray]]:
    """Of the network's answers from ``guesses`` (``(name, tgt_H_src)``, one forward), the
    :data:`TURNS_REFINED` proper ones with the highest agreement, ``(NAME+network, tgt_H_src)``."""
    answers = [(f"{name}+network", H) for (name, _), H in zip(guesses, network([H for _, H in guesses]))
               if H is not None and geo.is_proper(H, prep.src_wh)]
    return sorted(answers, key=lambda c: -score(c[1]))[:TURNS_REFINED]  # sorted: the first of equals first


def fine_agreement(prep: PreparedPair, tgt_H_src) -> float:
    """The NCC (:func:`ihn_cli.photometric.ncc`, on the overlap) of the images high-passed at
    :data:`FINE_SIGMA_PX` (:func:`ihn_cli.photometric.highpass`), at their own size, under ``tgt_H_src``."""
    s, t = prep.made(("fine", FINE_SIGMA_PX), lambda: tuple(highpass(g, FINE_SIGMA_PX) for g in prep.gray(None)))
    return ncc(s, t, tgt_H_src)[0]


def _then_ecc(best: Candidate, ecc, prep: PreparedPair, score) -> tuple[Candidate, str]:
    """``best``, or ECC's refinement of it (:data:`ECC_MAX_SIDE`'s rule), and what ECC did."""
    e = ecc(best.result.tgt_H_src, prep, ECC_MAX_SHIFT_MODEL_PX * max(prep.tgt_wh) / 128.0)
    if not e.refined:
        return best, f"; ECC not kept: {e.detail}"
    fine_before, fine_after = fine_agreement(prep, best.result.tgt_H_src), fine_agreement(prep, e.tgt_H_src)
    after = score(e.tgt_H_src)
    if not fine_after >= fine_before - ECC_FINE_TOLERANCE:
        return best, f"; ECC not kept: fine agreement went down ({fine_before:.4f} -> {fine_after:.4f})"
    if not after >= best.agreement - ECC_AGREEMENT_TOLERANCE:
        return best, f"; ECC not kept: agreement went down ({best.agreement:.4f} -> {after:.4f})"
    r = best.result
    # ECC's answer stands on the stage's evidence only where the stage kept its own answer.
    stats = {} if r.refined else {"patches": 0, "inliers": 0, "inlier_fraction": 0.0, "residual_px": None}
    r = dataclasses.replace(r, tgt_H_src=e.tgt_H_src, refined=True, status="ok", **stats)
    why = (f"; then ECC (fine agreement {fine_before:.4f} -> {fine_after:.4f}, agreement {best.agreement:.4f} -> "
           f"{after:.4f}): {e.detail}")
    return Candidate(f"{best.name}+ecc", r, after), why


def refine_or_restart(src_img, tgt_img, tgt_H_src, *, network=None, ecc=None, prepared=None, **kw) -> FullresResult:
    """:func:`refine_fullres` from ``tgt_H_src``, and from other starts when that answer is doubtful.

    The answer from ``tgt_H_src`` stands when it is :func:`sure`. Otherwise the stage runs from each
    start of each tier of :data:`TIERS` in turn, with a wider search
    (:data:`RETRY_START_ERROR_MODEL_PX`) and divergence limit (:data:`RETRY_MAX_SHIFT_MODEL_PX`),
    until a tier gives a sure answer. Every start that is a proper homography is a candidate, refined
    where the stage kept it; all are scored by one agreement on fixed sets of cells of both images, and
    :func:`choose` picks the answer; then ``ecc`` refines it where it applies. The answer's ``start``
    says which candidate won (``given``, ``given-wide``, ``features``, ``features-dense``,
    ``features+network``, ``turn90+network``, ``zoom0.5+network``, ``asift``, ``placed-src1``,
    ``placed-tgt2+network``, ..., each ending in
    ``+ecc`` where ECC's refinement was kept), its ``detail`` why; ``refined`` is False where the
    answer is a start no refinement kept.

    Args:
        network: None, or ``f([tgt_H_src, ...]) -> [tgt_H_src or None, ...]``: the network's answer
            on the source pre-warped by each estimate, composed with it (images' own pixels), all
            in one forward.
        ecc: None, or ``f(tgt_H_src, prepared, max_shift_px) -> RefineResult``
            (:func:`ihn_cli.refine.refine_ecc` on these images): tried from the chosen answer
            where both images' long sides are at most :data:`ECC_MAX_SIDE`.
        prepared: the :class:`ihn_cli.prepared.PreparedPair` of these images (None: made here).
        kw: as :func:`refine_fullres` (a ``max_shift_px`` or ``start_error_px`` given is used for
            every run).
    """
    t0 = time.perf_counter()
    prep = PreparedPair.of(src_img, tgt_img, prepared)
    src_wh, tgt_wh = prep.src_wh, prep.tgt_wh
    score = two_way_agreement_of(prep, kw.get("max_side", MAX_SIDE))
    first = refine_fullres(src_img, tgt_img, tgt_H_src, prepared=prep, **kw)
    # The given start is always the first candidate (-inf where it is not a proper homography);
    # another start the stage did not keep is one only where it is proper, and once, and not one of
    # the many guesses (GUESS_TIERS).
    given = Candidate("given", first, score(first.tgt_H_src) if geo.is_proper(first.tgt_H_src, src_wh) else -np.inf)
    candidates, tried = [given], []
    wide = {"max_shift_px": RETRY_MAX_SHIFT_MODEL_PX * max(tgt_wh) / 128.0,
            "start_error_px": RETRY_START_ERROR_MODEL_PX, **kw}
    for tier in () if sure(first) else TIERS:
        for name, H in _tier_starts(tier, prep, tgt_H_src, network, score):
            if H is None:
                tried.append(f"{name}: no estimate")
                continue
            r = refine_fullres(src_img, tgt_img, H, prepared=prep, **wide)
            if not r.refined:
                tried.append(f"{name}: {r.detail}")
            if r.refined or (tier not in GUESS_TIERS and name != "given-wide" and geo.is_proper(r.tgt_H_src, src_wh)):
                candidates.append(Candidate(name, r, score(r.tgt_H_src)))
        if any(sure(c.result) for c in candidates):
            break
    best, why = choose(candidates, src_wh, tgt_wh)
    then = ""
    if ecc is not None and max(src_wh + tgt_wh) <= ECC_MAX_SIDE and np.isfinite(best.agreement):
        best, then = _then_ecc(best, ecc, prep, score)
    r = dataclasses.replace(best.result, start=best.name, elapsed_ms=(time.perf_counter() - t0) * 1000.0)
    if sure(first):  # no other start tried
        r.detail += then
        return r
    listed = ", ".join(f"{c.name} {c.agreement:.4f}" + ("" if c.result.refined else " unrefined")
                       for c in candidates if c.name != best.name.removesuffix("+ecc") and np.isfinite(c.agreement))
    if best.name == "given" and not any(c.result.refined for c in candidates):  # nothing clearly better
        r.detail += "; from the other starts too: " + "; ".join(tried)
        if listed:
            r.detail += f" (agreement: given {best.agreement:.4f}; {listed})"
        r.detail += then
        return r
    r.detail = (f"from the {best.name} start (agreement {best.agreement:.4f}; {why}"
                + (f"; {listed}" if listed else "") + f"): {r.detail}{then}")
    return r
