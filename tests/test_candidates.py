"""The candidates of one pair's answer (ihn_cli.fullres.restart, ihn_cli.fullres.starts,
ihn_cli.prepared): ECC after the chosen answer on small images, the data made once per pair, the
network over the turned and zoomed source, nothing more run where the first answer is sure."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from cli_support import val_photo
from test_refine import moved, pair_with

from ihn_cli import geometry as geo
from ihn_cli.fullres import coarse_to_fine, restart
from ihn_cli.fullres import starts as S
from ihn_cli.fullres.restart import ECC_MAX_SIDE, from_given, refine_or_restart
from ihn_cli.prepared import PreparedPair
from ihn_cli.refine import RefineResult, refine_ecc

N = 128
H_SMALL = geo.disp_to_H(np.array([[5.0, -4.0], [-6.0, 3.0], [4.0, 7.0], [-3.0, -5.0]]), N, N)


def _gray(img):
    return cv2.cvtColor(np.float32(img) / 255.0, cv2.COLOR_RGB2GRAY)


def _ecc(src, tgt, calls=None):
    def ecc(H, prepared, max_shift_px):
        if calls is not None:
            calls.append(max_shift_px)
        return refine_ecc(src, tgt, H, prepared=prepared, max_shift_px=max_shift_px, ncc_tolerance=1e-3)

    return ecc


def test_ecc_polishes_the_chosen_answer_on_a_small_pair():
    src, tgt = (_gray(a) for a in pair_with(H_SMALL, N, N, seed=4))
    start = moved(H_SMALL, 0.8, N, N)
    alone = refine_or_restart(src, tgt, start)
    calls = []
    res = refine_or_restart(src, tgt, start, ecc=_ecc(src, tgt, calls))
    assert alone.start == "given" and res.start == "given+ecc" and res.refined and res.status == "ok", res.detail
    assert calls == [pytest.approx(restart.ECC_MAX_SHIFT_MODEL_PX)]  # px of the 128 frame: a polish, no search
    assert "; then ECC (fine agreement" in res.detail and res.detail.startswith(alone.detail)
    err = lambda H: geo.corner_error(H, H_SMALL, N, N)
    assert err(res.tgt_H_src) < err(alone.tgt_H_src) and err(res.tgt_H_src) < 0.05


def test_ecc_is_kept_only_where_the_fine_agreement_does_not_go_down():
    src, tgt = (_gray(a) for a in pair_with(H_SMALL, N, N, seed=4))
    off = np.array([[1, 0, 1.0], [0, 1, 0.0], [0, 0, 1]]) @ H_SMALL  # a pixel off: a worse answer

    def bad_ecc(H, prepared, max_shift_px):
        return RefineResult(off, True, "ok", "moved a pixel")

    res = refine_or_restart(src, tgt, moved(H_SMALL, 0.5, N, N), ecc=bad_ecc)
    assert res.start == "given" and "ECC not kept: fine agreement went down" in res.detail
    assert geo.corner_error(res.tgt_H_src, H_SMALL, N, N) < 0.3


def test_no_ecc_on_larger_images_and_nothing_else_where_the_first_answer_is_sure():
    from test_fullres import H_TRUE, H, W

    assert max(W, H) > ECC_MAX_SIDE
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    start = moved(H_TRUE, 3.0, W, H)
    never = lambda *a: pytest.fail("nothing more for a sure answer on a large pair")
    plain = refine_or_restart(src, tgt, start)
    res = refine_or_restart(src, tgt, start, network=never, ecc=never)
    assert restart.sure(res) and res.start == "given" and res.detail == plain.detail
    np.testing.assert_array_equal(res.tgt_H_src, plain.tgt_H_src)


@pytest.mark.slow
def test_the_pair_is_prepared_once_for_every_start(monkeypatch):
    from test_fullres import H_TRUE, H, W

    src, tgt = (_gray(a) for a in pair_with(H_TRUE, H, W, seed=2))
    made = []
    real = coarse_to_fine.texture
    monkeypatch.setattr(coarse_to_fine, "texture", lambda t, cell: made.append(t.shape) or real(t, cell))
    res = refine_or_restart(src, tgt, moved(H_TRUE, 25.0, W, H))  # far: the restarts run
    assert res.start != "given" and "given-wide" in res.detail  # several starts were refined ...
    levels = len(coarse_to_fine.level_factors(max(W, H)))
    assert len(made) == levels + 1  # ... on one pyramid, and the source's cells for the score once


def test_the_score_looks_both_ways_where_one_image_shows_a_small_part_of_the_other():
    from test_refine import texture

    from ihn_cli.fullres.coarse_to_fine import agreement_of, two_way_agreement_of

    tgt = texture(240, 320, seed=7)
    tgt_H_src = np.array([[1 / 3, 0, 110.0], [0, 1 / 3, 80.0], [0, 0, 1]])  # the target's middle ninth, 3x
    src = cv2.warpPerspective(tgt, tgt_H_src, (320, 240), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    prep = PreparedPair(_gray(src), _gray(tgt))
    # The truth covers a ninth of the target's cells, all of the source's.
    assert agreement_of(prep)(tgt_H_src) < 0.2 and two_way_agreement_of(prep)(tgt_H_src) > 0.4
    assert two_way_agreement_of(prep)(np.eye(3)) < 0.1


def test_a_prepared_pair_holds_its_own_images():
    a, b = np.zeros((8, 8), np.float32), np.ones((8, 8), np.float32)
    prep = PreparedPair(a, b)
    assert PreparedPair.of(a, b, prep) is prep and PreparedPair.of(a, b, None) is not prep
    with pytest.raises(ValueError, match="other images"):
        PreparedPair.of(b, a, prep)
    assert prep.made("k", lambda: [1]) is prep.made("k", lambda: [2])


def test_the_turned_and_zoomed_starts():
    names = [n for n, _ in S.turn_zoom_starts((40, 30), (80, 60))]
    assert len(names) == len(set(names)) == len(S.TURNS) * len(S.ZOOMS) - 1
    assert {"turn90", "turn180", "zoom0.5", "zoom2", "turn270-zoom2"} <= set(names)
    M = S.similarity((40, 30), (80, 60), 90, 0.5)
    np.testing.assert_allclose(geo.project(M, np.array([[19.5, 14.5]])), [[39.5, 29.5]])  # centre to centre
    # A quarter turn counter-clockwise on screen (y down): a step right becomes a step up, scaled by
    # 0.5 x the size ratio 2.
    np.testing.assert_allclose(geo.project(M, np.array([[20.5, 14.5]])) - [[39.5, 29.5]], [[0, -1.0]], atol=1e-12)


def test_from_given():
    assert from_given(None) and from_given("given") and from_given("given-wide+ecc")
    assert not from_given("features") and not from_given("turn180+network") and not from_given("asift+ecc")




@pytest.mark.slow
def test_a_pair_turned_half_round_is_solved_by_the_network_over_the_turned_source(monkeypatch):
    from ihn_cli.api import Aligner

    photo = val_photo("gcompris_explore_monuments_326398.jpg")
    img = cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2RGB)
    w, h, x0, y0 = 400, 300, 300, 200
    tgt = np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w])
    src_H_tgt = S.similarity((w, h), (w, h), 180, 1.0) @ geo.disp_to_H(
        np.array([[6.0, -4.0], [-5.0, 3.0], [4.0, 6.0], [-3.0, -5.0]]), h, w)
    src_H_img = src_H_tgt @ np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    src = cv2.warpPerspective(img, src_H_img, (w, h), flags=cv2.INTER_LINEAR)
    truth = geo.invert(src_H_tgt)
    # Without features (as on a pair they cannot match), the network over the source turned half
    # round is the one candidate near the answer.
    monkeypatch.setattr(S, "feature_start", lambda prep: None)
    monkeypatch.setattr(S, "dense_feature_start", lambda *a, **k: None)
    res = Aligner.from_pretrained("ihn-1s", device="cpu").align(src, tgt)
    assert res.refine_start.startswith("turn180"), res.refine_detail
    assert res.refined and geo.corner_error(res.tgt_H_src, truth, h, w) < 0.5


@pytest.mark.slow
def test_a_strongly_tilted_pair_is_solved_by_the_affine_features():
    from ihn_cli.api import Aligner

    photo = val_photo("gcompris_explore_monuments_326398.jpg")
    w, h = 360, 270
    tgt = cv2.resize(cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2RGB), (w, h), interpolation=cv2.INTER_AREA)
    # The target seen by a camera turned far to the side: squeezed 3x across, turned 40 degrees,
    # with some perspective; SIFT finds no model on it, nor does the network from any start.
    centre = np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2], [0, 0, 1.0]])
    a = np.deg2rad(40.0)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    src_H_tgt = np.linalg.inv(centre) @ np.array([[1, 0, 0], [0, 1, 0], [8e-4, 0, 1]]) @ np.diag([1 / 3, 1, 1]) @ turn @ centre
    src = cv2.warpPerspective(tgt, src_H_tgt, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    res = Aligner.from_pretrained("ihn-1s", device="cpu").align(src, tgt)
    assert res.refine_start.startswith("asift") and res.refined, res.refine_detail
    # The error where both images show the scene: target pixels sent back to the source and forth.
    grid = np.stack(np.meshgrid(np.linspace(40, w - 40, 8), np.linspace(30, h - 30, 6)), -1).reshape(-1, 2)
    back = geo.project(src_H_tgt, grid)
    assert np.mean(np.linalg.norm(geo.project(res.tgt_H_src, back) - grid, axis=1)) < 1.0


def _magnified_detail(img, zoom: float, turn_deg: float, centre_xy, wh):
    """A ``wh`` view of ``img`` magnified ``zoom`` times and turned ``turn_deg``, centred on the
    image's point ``centre_xy`` (the scene goes on as its mirror image); its ``img_H_view``."""
    w, h = wh
    a = np.deg2rad(turn_deg)
    R = np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1.0]]) / zoom
    R[2, 2] = 1.0
    img_H_view = (np.array([[1, 0, centre_xy[0]], [0, 1, centre_xy[1]], [0, 0, 1.0]]) @ R
                  @ np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2], [0, 0, 1.0]]))
    view = cv2.warpPerspective(img, img_H_view, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REFLECT)
    return view, img_H_view


@pytest.mark.slow
def test_a_magnified_detail_of_the_target_is_placed(monkeypatch):
    photo = val_photo("gcompris_explore_monuments_326398.jpg")
    w, h = 480, 360
    tgt = cv2.resize(cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2RGB), (w, h), interpolation=cv2.INTER_AREA)
    # The source: a part of the target magnified 2.5 times and turned 30 degrees, near its corner
    # (some of the source beyond the target's edge): about a seventh of the target overlaps.
    src, truth = _magnified_detail(tgt, 2.5, 30.0, (w - 120, 120), (w, h))
    # Without features (as on a pair they cannot match) nothing else comes near the answer.
    for name in ("feature_start", "affine_feature_start"):
        monkeypatch.setattr(S, name, lambda prep: None)
    monkeypatch.setattr(S, "dense_feature_start", lambda *a, **k: None)
    src_g, tgt_g = _gray(src), _gray(tgt)
    res = refine_or_restart(src_g, tgt_g, np.eye(3))
    assert res.start.startswith("placed-src") and res.refined, res.detail
    grid = np.stack(np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 7)), -1).reshape(-1, 2)
    inside = grid[np.all((geo.project(truth, grid) >= 0) & (geo.project(truth, grid) <= [w - 1, h - 1]), axis=1)]
    assert len(inside) >= 10
    err = np.linalg.norm(geo.project(res.tgt_H_src, inside) - geo.project(truth, inside), axis=1)
    assert err.mean() < 0.5, err.mean()
    # Where the first answer is sure, no placement is searched for.
    monkeypatch.setattr(restart, "placement_starts", lambda prep: pytest.fail("placement searched"))
    again = refine_or_restart(src_g, tgt_g, truth)
    assert again.start == "given" and again.refined


def test_masked_ncc_is_matchtemplates_ncc_where_the_template_lies_inside():
    from ihn_cli.fullres.placement import masked_ncc

    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.random((40, 50)).astype(np.float32), (0, 0), 1.5).astype(np.float64)
    tpl = img[7:16, 12:23].copy()
    r = masked_ncc(img, tpl, np.ones_like(tpl), 0.5 * tpl.size)
    h, w = tpl.shape
    inside = r[h - 1:img.shape[0], w - 1:img.shape[1]]  # offsets that keep the template on the image
    want = cv2.matchTemplate(img.astype(np.float32), tpl.astype(np.float32), cv2.TM_CCOEFF_NORMED)
    assert np.allclose(inside, want, atol=1e-4)
    assert np.unravel_index(np.argmax(r), r.shape) == (7 + h - 1, 12 + w - 1)
    # half the template off the image's left edge: still its own place, over the pixels both hold
    part = np.zeros_like(tpl)
    part[:, 5:] = 1.0
    shifted = masked_ncc(img[:, 17:], tpl, part, 0.3 * tpl.size)
    assert np.unravel_index(np.argmax(shifted), shifted.shape) == (7 + h - 1, 12 - 17 + w - 1)
