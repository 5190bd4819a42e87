"""The full-resolution refinement's retries (ihn_cli.fullres.restart): recovery from a start beyond
the search, the order of the starts, no retry for a sure answer, refusal of unrelated images."""

from __future__ import annotations

import numpy as np
import pytest

from ihn_cli import fullres as fr
from ihn_cli import geometry as geo
from ihn_cli.fullres import SURE_INLIER_FRACTION, dense_feature_start, refine_or_restart

from test_fullres import H, H_TRUE, W
from test_refine import moved, pair_with, texture


@pytest.mark.slow
def test_a_start_far_beyond_the_search_is_recovered_from_the_feature_starts():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    start = moved(H_TRUE, 25.0, W, H)  # 10 px of the 128 frame: beyond the first run's search
    first = fr.refine_fullres(src, tgt, start)
    assert not first.refined or geo.corner_error(first.tgt_H_src, H_TRUE, H, W) > 1.0
    res = refine_or_restart(src, tgt, start)
    assert res.refined and res.start != "given", res.detail
    assert res.detail.startswith(f"from the {res.start} start (agreement")
    assert geo.corner_error(res.tgt_H_src, H_TRUE, H, W) < 0.1


@pytest.mark.slow
def test_a_network_start_is_tried_after_a_feature_start():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    calls = []

    def network(starts):
        calls.extend(np.array(H_) for H_ in starts)
        return [None] * len(starts)  # degenerate answers: no start

    res = refine_or_restart(src, tgt, moved(H_TRUE, 25.0, W, H), network=network)
    assert res.refined and not res.start.endswith("+network")
    assert 1 <= len(calls) <= 2  # one per feature start that gave an estimate
    assert geo.corner_error(calls[0], H_TRUE, H, W) < 3.0  # SIFT's estimate, before any refinement


def test_a_sure_first_answer_is_not_retried():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    res = refine_or_restart(src, tgt, moved(H_TRUE, 3.0, W, H),
                               network=lambda Hs: pytest.fail("no retry for a sure answer"))
    assert res.refined and res.start == "given" and res.inlier_fraction >= SURE_INLIER_FRACTION


def test_unrelated_images_are_refused_from_every_start():
    src, tgt = texture(H, W, seed=5), texture(H, W, seed=6)
    start = moved(H_TRUE, 2.0, W, H)
    res = refine_or_restart(src, tgt, start, network=lambda Hs: list(Hs))
    assert not res.refined and res.start == "given" and "from the other starts too" in res.detail
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(start))


def test_dense_feature_start_on_a_small_pair():
    w, h = 120, 90
    H_small = geo.disp_to_H(np.array([[6.0, -4.0], [-5.0, 3.0], [4.0, 7.0], [-3.0, -5.0]]), h, w)
    src, tgt = pair_with(H_small, h, w, seed=11)
    est = dense_feature_start(src, tgt)
    assert est is not None and geo.corner_error(est, H_small, h, w) < 1.0
    assert dense_feature_start(texture(h, w, seed=1), np.full((h, w, 3), 90, np.uint8)) is None


# ----------------------------------------------------------------------------------------------
# every start is a candidate: the choice among them


def _candidate(name, agreement, refined, H=None):
    from ihn_cli.fullres.restart import Candidate

    r = fr.FullresResult(np.eye(3) if H is None else H, refined, "ok" if refined else "worse", "")
    return Candidate(name, r, agreement)


def test_an_unrefined_start_wins_only_clearly_above_the_trusted_candidate_or_far_from_the_given_one():
    from ihn_cli.fullres.restart import NEAR_MODEL_PX, UNREFINED_MARGIN, choose

    m, wh = UNREFINED_MARGIN, (256, 192)
    assert 0 < m < 0.2
    pick = lambda cands: choose(cands, wh, wh)  # noqa: E731
    near_px = NEAR_MODEL_PX * 256 / 128
    shifted = lambda px: np.array([[1.0, 0, px], [0, 1, 0], [0, 0, 1]])  # noqa: E731
    # None refined: the given start is trusted; a start near it must beat it by the margin ...
    given = _candidate("given", 0.30, False)
    near = _candidate("features", 0.30 + 0.99 * m, False, shifted(0.9 * near_px))
    assert pick([given, near])[0] is given
    best, why = pick([given, _candidate("features", 0.30 + 1.01 * m, False), _candidate("dense", 0.31, False)])
    assert best.name == "features" and why.startswith("unrefined") and why.endswith("above the given start")
    # ... one far from it is another answer: the higher agreement wins.
    far = _candidate("dense", 0.31, False, shifted(1.1 * near_px))
    best, why = pick([given, far])
    assert best is far
    assert why == f"unrefined, 0.0100 above the given start and {1.1 * near_px:.0f} px from it; none refined"
    assert pick([given, _candidate("dense", 0.29, False, shifted(1.1 * near_px))])[0] is given
    assert pick([given, near, far])[0] is given  # the best is near the given start and not clearly above it
    # Some refined: the best refined one is trusted, and it takes an unrefined start (the given
    # one included) clearly above it to beat it, near or far.
    refined = [_candidate("given-wide", 0.60, True), _candidate("features", 0.70, True)]
    far_other = _candidate("dense", 0.70 + 0.99 * m, False, shifted(10 * near_px))
    assert pick([given] + refined + [far_other])[0] is refined[1]
    best, why = pick([given] + refined + [_candidate("dense", 0.70 + 1.01 * m, False)])
    assert best.name == "dense" and why.endswith("above the best refined candidate, features")
    assert pick([_candidate("given", 0.80, False)] + refined)[0].name == "given"
    # Ties go to the earlier candidate; a given start that is no homography loses to any other.
    tie = [given, _candidate("a", 0.5, True), _candidate("b", 0.5, True)]
    assert pick(tie)[0].name == "a"
    assert pick([given, _candidate("a", 0.30, False, shifted(10 * near_px))])[0] is given
    best, why = pick([_candidate("given", -np.inf, False), _candidate("features", -0.2, False)])
    assert best.name == "features" and "not a proper homography" in why


def _refuse_every_refinement(monkeypatch):
    """Make the stage refuse every start, as it does where the agreement on its inlier cells dips."""
    import dataclasses

    from ihn_cli.fullres import restart

    real = restart.refine_fullres

    def refused(src, tgt, H, **kw):
        r = real(src, tgt, H, **kw)
        return dataclasses.replace(r, tgt_H_src=geo.normalize(np.asarray(H, np.float64)), refined=False,
                                   status="worse", detail="agreement went down (forced)")

    monkeypatch.setattr(restart, "refine_fullres", refused)


@pytest.mark.slow
def test_the_best_candidate_wins_when_the_refinement_of_every_start_is_refused(monkeypatch):
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    far = moved(H_TRUE, 25.0, W, H)  # the given start: 10 px of the 128 frame off
    _refuse_every_refinement(monkeypatch)
    res = refine_or_restart(src, tgt, far)
    assert not res.refined and res.status == "worse" and res.start in ("features", "features-dense"), res.detail
    assert res.detail.startswith(f"from the {res.start} start (agreement") and "unrefined" in res.detail
    assert "above the given start" in res.detail
    assert geo.corner_error(res.tgt_H_src, H_TRUE, H, W) < 1.0  # SIFT's answer, not the far start
    # With the feature starts near the given one and not clearly better, the given start stands;
    # so it does where they are far from it and agree less.
    near = moved(H_TRUE, 0.3, W, H)
    res = refine_or_restart(src, tgt, near)
    assert not res.refined and res.start == "given" and "from the other starts too" in res.detail
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(near))
    from ihn_cli.fullres import restart

    monkeypatch.setattr(restart.S, "feature_start", lambda prep: moved(H_TRUE, 20.0, W, H, seed=3))
    monkeypatch.setattr(restart.S, "dense_feature_start", lambda *a, **k: moved(H_TRUE, 30.0, W, H, seed=4))
    monkeypatch.setattr(restart.S, "affine_feature_start", lambda prep: moved(H_TRUE, 25.0, W, H, seed=5))
    res = refine_or_restart(src, tgt, near)
    assert not res.refined and res.start == "given" and "from the other starts too" in res.detail
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(near))
