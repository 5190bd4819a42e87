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


def test_a_start_far_beyond_the_search_is_recovered_from_the_feature_starts():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    start = moved(H_TRUE, 25.0, W, H)  # 10 px of the 128 frame: beyond the first run's search
    first = fr.refine_fullres(src, tgt, start)
    assert not first.refined or geo.corner_error(first.tgt_H_src, H_TRUE, H, W) > 1.0
    res = refine_or_restart(src, tgt, start)
    assert res.refined and res.start != "given", res.detail
    assert res.detail.startswith(f"from the {res.start} start (agreement")
    assert geo.corner_error(res.tgt_H_src, H_TRUE, H, W) < 0.1


def test_a_network_start_is_tried_after_a_feature_start():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    calls = []

    def network(tgt_H_src):
        calls.append(np.array(tgt_H_src))
        return None  # a degenerate answer: no start

    res = refine_or_restart(src, tgt, moved(H_TRUE, 25.0, W, H), network=network)
    assert res.refined and not res.start.endswith("+network")
    assert 1 <= len(calls) <= 2  # one per feature start that gave an estimate
    assert geo.corner_error(calls[0], H_TRUE, H, W) < 3.0  # SIFT's estimate, before any refinement


def test_a_sure_first_answer_is_not_retried():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    res = refine_or_restart(src, tgt, moved(H_TRUE, 3.0, W, H),
                               network=lambda H_: pytest.fail("no retry for a sure answer"))
    assert res.refined and res.start == "given" and res.inlier_fraction >= SURE_INLIER_FRACTION


def test_unrelated_images_are_refused_from_every_start():
    src, tgt = texture(H, W, seed=5), texture(H, W, seed=6)
    start = moved(H_TRUE, 2.0, W, H)
    res = refine_or_restart(src, tgt, start, network=lambda H_: H_)
    assert not res.refined and res.start == "given" and "from the other starts too" in res.detail
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(start))


def test_dense_feature_start_on_a_small_pair():
    w, h = 120, 90
    H_small = geo.disp_to_H(np.array([[6.0, -4.0], [-5.0, 3.0], [4.0, 7.0], [-3.0, -5.0]]), h, w)
    src, tgt = pair_with(H_small, h, w, seed=11)
    est = dense_feature_start(src, tgt)
    assert est is not None and geo.corner_error(est, H_small, h, w) < 1.0
    assert dense_feature_start(texture(h, w, seed=1), np.full((h, w, 3), 90, np.uint8)) is None
