"""The full-resolution refinement (ihn_cli.fullres): recovery, moving objects, refusal, the API's
dispatch; and the full-resolution test pairs (ihn_cli.evaluate.fullres_protocol)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ihn_cli import fullres as fr
from ihn_cli import geometry as geo
from ihn_cli.evaluate import fullres_protocol as fp
from ihn_cli.fullres import cells as fc
from ihn_cli.fullres import coarse_to_fine, matching, polishing
from ihn_cli.fullres.matching import AMBIGUOUS_NCC, AMBIGUOUS_PX

from test_refine import moved, pair_with, texture

W, H = 320, 240
H_TRUE = geo.disp_to_H(np.array([[9.0, -6.0], [-10.0, 5.0], [7.0, 12.0], [-5.0, -8.0]]), H, W)


def test_recovers_a_known_homography_to_subpixel_from_a_start_several_px_off():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    for r in (3.0, 6.0):
        start = moved(H_TRUE, r, W, H)
        res = fr.refine_fullres(src, tgt, start)
        assert res.refined and res.status == "ok", res.detail
        assert geo.corner_error(res.tgt_H_src, H_TRUE, H, W) < 0.1
        assert res.ncc_after > res.ncc_before
        assert res.levels == len(fr.level_factors(W)) and res.inliers >= fr.MIN_INLIERS and res.inlier_fraction > 0.9
        assert res.residual_px is not None and res.residual_px < 0.2
        stats = res.stats()
        assert set(stats) == {"patches", "inliers", "inlier_fraction", "residual_px"}


def test_objects_pasted_on_the_source_are_outliers():
    src, tgt = pair_with(H_TRUE, H, W, seed=4)
    src = src.copy()
    other = texture(H, W, seed=9)
    # Two people-sized blocks of unrelated texture: they move with nothing in the target.
    src[30:150, 40:90] = other[30:150, 40:90]
    src[100:220, 220:270] = other[100:220, 220:270]
    res = fr.refine_fullres(src, tgt, moved(H_TRUE, 4.0, W, H))
    assert res.refined, res.detail
    assert geo.corner_error(res.tgt_H_src, H_TRUE, H, W) < 0.15
    assert res.inliers < res.patches  # the cells on the blocks were thrown out


def test_unrelated_images_are_refused_and_the_start_kept():
    src = texture(H, W, seed=5)
    tgt = texture(H, W, seed=6)
    start = moved(H_TRUE, 2.0, W, H)
    res = fr.refine_fullres(src, tgt, start)
    assert not res.refined and res.status == "failed" and "too few" in res.detail
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(start))


def test_a_flat_target_is_refused():
    src, _ = pair_with(H_TRUE, H, W)
    res = fr.refine_fullres(src, np.full((H, W, 3), 128, np.uint8), H_TRUE)
    assert not res.refined and res.status == "failed" and res.patches == 0


def test_the_divergence_limit_keeps_the_start():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    start = moved(H_TRUE, 3.0, W, H)
    res = fr.refine_fullres(src, tgt, start, max_shift_px=1.0)
    assert not res.refined and res.status == "diverged"
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(start))


def test_percentile_and_median_are_numpys_to_the_bit():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 7, 10, 11, 99, 100, 101, 144, 1200):
        for a in (rng.random(n), rng.integers(0, 4, n).astype(np.float64), np.zeros(n),
                  rng.standard_normal((n, 1)) * 1e6, rng.random(n) ** 3 * 1e-7):
            assert fr.median(a) == np.median(a), n
            for q in (0, 10, 50, 89.5, 90, 99, 100):
                assert fr.percentile(a, q) == np.percentile(a, q), (n, q)


def test_level_factors():
    assert fr.level_factors(160) == [1.0]
    assert fr.level_factors(400) == [0.5, 1.0]
    assert fr.level_factors(4000) == [0.25, 0.5, 1.0]


def test_the_schedule_covers_the_start_error_at_the_coarsest_level_and_ends_at_the_working_size():
    # 4 px of the 128 frame at 1/4 of a 1000 px target: ceil(4 * 250 / 128) = 8 px.
    assert coarse_to_fine.schedule([0.25, 0.5, 1.0], 1000, 4.0) == [(0.25, 8), (0.5, 3), (1.0, 3), (1.0, 2)]
    assert coarse_to_fine.schedule([1.0], 160, 4.0) == [(1.0, 5), (1.0, 2)]
    assert coarse_to_fine.schedule([1.0], 64, 4.0) == [(1.0, coarse_to_fine.FINE_RADIUS), (1.0, 2)]


def test_aligner_dispatches_fullres_and_reports_its_evidence():
    import torch

    from ihn_cli.api import Aligner
    from ihn_cli.model import PRESETS, build_model

    torch.manual_seed(0)
    config = dict(PRESETS["ihn-1s"], iters=1)
    aligner = Aligner(build_model(config), config, device="cpu")
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    res = aligner.align(src, tgt, refine="fullres")
    assert res.refine_status in ("ok", "failed", "diverged", "worse")  # a random network: any verdict
    assert res.refine_detail and set(res.refine_stats) == {"patches", "inliers", "inlier_fraction", "residual_px"}
    d = res.to_dict()
    assert d["refine_stats"] == res.refine_stats and d["refine_detail"] == res.refine_detail
    off = aligner.align(src, tgt, refine="none")
    assert off.refine_stats is None and off.refine_status == "off"


def test_fullres_pairs_are_deterministic_and_their_ground_truth_holds():
    photo = texture(300, 420, seed=7)
    donor = texture(300, 420, seed=8)
    a = fp.fullres_pairs([photo, donor], 3, seed=5)
    b = fp.fullres_pairs([photo, donor], 3, seed=5)
    for x, y in zip(a[0] + a[1], b[0] + b[1]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[2], b[2])
    src, tgt, H_gt = a[0][0], a[1][0], a[2][0]
    assert src.shape == tgt.shape == (200, 280, 3) and src.dtype == np.uint8
    # Corners move by up to 25 % of the size; the truth maps the source onto the target.
    disp = geo.project(H_gt, geo.image_corners(200, 280)) - geo.image_corners(200, 280)
    assert np.all(np.abs(disp) <= [0.25 * 280 + 1, 0.25 * 200 + 1]) and np.abs(disp).max() > 5
    warped = cv2.warpPerspective(src, H_gt, (280, 200)).astype(np.float32)
    inside = cv2.warpPerspective(np.ones((200, 280), np.float32), H_gt, (280, 200)) > 0.999
    g = lambda im: cv2.GaussianBlur(cv2.cvtColor(im.astype(np.float32), cv2.COLOR_RGB2GRAY), (0, 0), 2)  # noqa: E731
    right = np.corrcoef(g(warped)[inside], g(tgt.astype(np.float32))[inside])[0, 1]
    shifted = np.corrcoef(g(warped)[inside], np.roll(g(tgt.astype(np.float32)), 6, axis=1)[inside])[0, 1]
    assert right > 0.5 and right > shifted + 0.1
    big = fp.fullres_pairs([photo, donor], 1, seed=5, upscale=2.0)
    assert big[0][0].shape == (400, 560, 3)


def test_fullres_pairs_need_photos():
    with pytest.raises(ValueError):
        fp.fullres_pairs([], 1, seed=0)


# ----------------------------------------------------------------------------------------------
# convergence of the finest level, the last step, the agreement score


def test_the_finest_level_runs_until_its_update_is_small(monkeypatch):
    # A matcher that reads every shift 40 % short (as a subpixel peak biased toward the integer
    # pixel does): the planned runs stop short of the answer, the runs to convergence reach it.
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    start = moved(H_TRUE, 3.0, W, H)
    exact = matching.match_patches

    def short(*args, **kw):
        centres, shifts, weights = exact(*args, **kw)
        return centres, 0.6 * shifts, weights

    monkeypatch.setattr(matching, "match_patches", short)
    monkeypatch.setattr(polishing, "POLISH_ITERS", 0)  # the last step would hide it
    converged = fr.refine_fullres(src, tgt, start)
    assert converged.refined, converged.detail
    monkeypatch.setattr(coarse_to_fine, "MAX_EXTRA_RUNS", 0)
    planned = fr.refine_fullres(src, tgt, start)
    assert geo.corner_error(converged.tgt_H_src, H_TRUE, H, W) < 0.1 < geo.corner_error(planned.tgt_H_src, H_TRUE, H, W)


def test_polish_reaches_the_truth_from_half_a_pixel_off_with_objects_pasted():
    from ihn_cli.photometric import gray_float

    src, tgt = pair_with(H_TRUE, H, W, seed=4)
    src = src.copy()
    src[30:150, 40:90] = texture(H, W, seed=9)[30:150, 40:90]  # a block that moved: its cells disagree
    s, t = (fc.prefilter(gray_float(a)[0]) for a in (src, tgt))
    start = moved(H_TRUE, 0.5, W, H)
    ys, xs = np.mgrid[8:H - 24:16, 8:W - 24:16]
    cells = np.c_[xs.ravel(), ys.ravel()]
    polished = fr.polish(s, t, start, cells, 16)
    assert geo.corner_error(polished, H_TRUE, H, W) < 0.02
    assert fr.polish(s, t, start, cells[:5], 16) is None  # too few cells
    np.testing.assert_allclose(fr.polish(s, t, start, cells, 16, iters=0), geo.normalize(start), atol=1e-9)


def test_a_singular_start_is_refused_not_raised():
    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    res = fr.refine_fullres(src, tgt, np.zeros((3, 3)))
    assert not res.refined and res.status == "failed" and "not a usable" in res.detail


def test_agreement_is_highest_at_the_truth_and_counts_cells_off_the_source_as_zero():
    from ihn_cli.photometric import gray_float

    src, tgt = pair_with(H_TRUE, H, W, seed=2)
    s, t = gray_float(src)[0], gray_float(tgt)[0]
    right = fr.agreement(s, t, H_TRUE)
    assert right > 0.8
    assert right > fr.agreement(s, t, moved(H_TRUE, 1.0, W, H)) > fr.agreement(s, t, moved(H_TRUE, 4.0, W, H))
    # Half the target off the source: those cells count as 0, whatever the rest agrees.
    off = geo.compose(np.array([[1.0, 0, W / 2], [0, 1, 0], [0, 0, 1]]), H_TRUE)
    assert fr.agreement(s, t, off) < 0.6 * right


# ----------------------------------------------------------------------------------------------
# the CLI: ihn compare --protocol fullres, ihn bench --size


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    from ihn_cli.imageio import write_image

    d = tmp_path_factory.mktemp("photos")
    for k in range(2):
        write_image(str(d / f"p{k}.png"), texture(150, 210, seed=20 + k))
    return str(d)


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    from cli_support import make_weights

    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    make_weights(path)
    return str(path)


@pytest.mark.slow
def test_compare_fullres_protocol(photos, tiny_weights):
    import json

    from cli_support import ihn

    r = ihn(["compare", photos, "--protocol", "fullres", "--pairs", 3, "--seed", 4,
             "--methods", f"ihn:{tiny_weights}+fullres,sift", "--device", "cpu", "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["pairs"] == 3 and rec["protocol"] == "fullres" and rec["seed"] == 4 and rec["upscale"] == 1.0
    assert [m["label"] for m in rec["methods"]] == ["tiny+fullres", "SIFT+RANSAC"]
    assert all(m["n"] == 3 and len(m["ace"]) == 3 for m in rec["methods"])
    head = f"3 full-resolution pairs from {photos}: 140x100 to 140x100, corners moved up to 25 %"
    assert " ".join(r.stderr.split()).startswith(head)
    again = json.loads(ihn(["compare", photos, "--protocol", "fullres", "--pairs", 3, "--seed", 4,
                            "--methods", "sift", "--format", "json"]).stdout)
    assert again["methods"][0]["ace"] == rec["methods"][1]["ace"]  # seeded: the same pairs
    big = ihn(["compare", photos, "--protocol", "fullres", "--pairs", 1, "--upscale", 2, "--methods", "sift"])
    assert big.exit_code == 0 and "upscaled 2x: 280x200 to 280x200" in " ".join(big.stderr.split())


def test_bench_fullres_times_the_stage_next_to_sift(tiny_weights):
    import json

    from cli_support import ihn

    r = ihn(["bench", "--weights", tiny_weights, "--fullres", "200x150", "--pairs", 2, "--warmup", 0, "--device", "cpu",
             "--format", "json"])
    assert r.exit_code == 0, r.stderr
    f = json.loads(r.stdout)["fullres"]
    assert f["size"] == [200, 150] and f["megapixels"] == pytest.approx(0.03)
    assert 0 < f["latency_ms"]["min"] <= f["latency_ms"]["median"]
    assert f["s_per_megapixel"] == pytest.approx(f["latency_ms"]["median"] / 1000 / 0.03, rel=1e-3)
    assert f["baseline"]["label"] == "SIFT+RANSAC" and f["ratio"] > 0
    assert "full-resolution refinement" in r.stderr and "SIFT+RANSAC" in r.stderr
    bad = ihn(["bench", "--fullres", "200by150", "--random-init"])
    assert bad.exit_code == 2 and "'200by150' is not WxH" in bad.stderr


def test_cell_crops_and_grids_are_the_cells_pixels():
    img = np.arange(40 * 50, dtype=np.float32).reshape(40, 50)
    cells = np.array([[0, 0], [34, 24], [7, 3]])
    crops = fc.crop_cells(img, cells, 16)
    for crop, (x, y) in zip(crops, cells):
        np.testing.assert_array_equal(crop, img[y : y + 16, x : x + 16])
    grid = fc.cell_grid(cells, 16).reshape(3, 16, 16, 2)
    np.testing.assert_array_equal(grid[1, 2, 5], [34 + 5, 24 + 2])  # (x, y) of row 2, column 5 of cell 1


def _match_patches_one_by_one(templates, tgt, cells, radius, unique=False):
    """match_patches written cell by cell, as the definition to check the vectorised one against."""
    n = 2 * radius + 1
    out = []
    for tpl, (x0, y0) in zip(templates, cells):
        if not np.isfinite(tpl).all():
            continue
        p = tpl.shape[0]
        r = cv2.matchTemplate(tgt[y0 - radius : y0 + p + radius, x0 - radius : x0 + p + radius], tpl,
                              cv2.TM_CCOEFF_NORMED).astype(np.float64)
        _, peak, _, (px, py) = cv2.minMaxLoc(r)
        if not peak >= fr.MIN_PATCH_NCC or px in (0, n - 1) or py in (0, n - 1):
            continue
        others = [r[y, x] for y in range(n) for x in range(n) if max(abs(x - px), abs(y - py)) >= AMBIGUOUS_PX
                  and r[y, x] >= r[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2].max()]
        if unique and others and max(others) >= peak - AMBIGUOUS_NCC:
            continue  # another local maximum nearly as high

        def vertex(a, b, c):
            den = a - 2 * b + c
            return 0.0 if den >= 0 else min(max(0.5 * (a - c) / den, -0.5), 0.5)

        lf, rt, up, dn = r[py, px - 1], r[py, px + 1], r[py - 1, px], r[py + 1, px]
        curv = min(2 * peak - lf - rt, 2 * peak - up - dn)
        out.append((x0 + 0.5 * (p - 1), y0 + 0.5 * (p - 1), px + vertex(lf, peak, rt) - radius,
                    py + vertex(up, peak, dn) - radius, max(curv, 0.0) / max(1.0 - peak, 1e-3)))
    return np.array(out).reshape(-1, 5)


def test_match_patches_equals_its_cell_by_cell_definition():
    from ihn_cli.photometric import gray_float

    src, tgt = pair_with(H_TRUE, H, W, seed=3)
    s, t = (fc.prefilter(gray_float(a)[0]) for a in (src, tgt))
    ys, xs = np.mgrid[8:H - 24:16, 8:W - 24:16]
    cells = np.c_[xs.ravel(), ys.ravel()]
    templates = fc.sample(s, geo.invert(moved(H_TRUE, 1.5, W, H)), cells, 16)
    templates[3] = np.nan  # off the source: skipped
    templates[5] = templates[5][::-1]  # no clear peak: dropped
    centres, shifts, weights = fr.match_patches(templates, t, cells, 4)
    np.testing.assert_array_equal(np.c_[centres, shifts, weights], _match_patches_one_by_one(templates, t, cells, 4))
    assert 0 < len(centres) < len(cells) - 1
    centres, shifts, weights = fr.match_patches(templates, t, cells, 8, unique=True)
    np.testing.assert_array_equal(np.c_[centres, shifts, weights],
                                  _match_patches_one_by_one(templates, t, cells, 8, unique=True))
    empty = fr.match_patches(templates[:0], t, cells[:0], 4)
    assert [a.shape for a in empty] == [(0, 2), (0, 2), (0,)]


def test_a_cell_of_a_repetitive_pattern_is_dropped():
    # Stripes of a 6 px period: a +-8 px window holds three equally good places for the cell.
    rng = np.random.default_rng(0)
    xs = np.arange(96, dtype=np.float32)
    stripes = np.tile(0.5 + 0.4 * np.sin(2 * np.pi * xs / 6.0), (96, 1)) + 0.01 * rng.standard_normal((96, 96))
    noise = cv2.GaussianBlur(rng.random((96, 96), dtype=np.float32), (0, 0), 1.5)
    for img, kept in ((stripes.astype(np.float32), 0), (noise, 1)):
        cells = np.array([[40, 40]])
        template = img[41:57, 41:57][None].copy()  # the cell's content 1 px off
        centres, shifts, _ = fr.match_patches(template, img, cells, 8, unique=True)
        assert len(centres) == kept
        if kept:
            np.testing.assert_allclose(shifts[0], [1.0, 1.0], atol=0.1)
        assert len(fr.match_patches(template, img, cells, 8)[0]) == 1  # without the test: kept
    r = np.full((9, 9), 0.1, np.float32)
    r[4, 4], r[4, 8], r[4, 6] = 0.9, 0.89, 0.895  # (8, 4): 4 px away; (6, 4): a shoulder 2 px away
    r[4, 7] = 0.5
    assert matching.second_peak(r, 4, 4) == pytest.approx(0.89)
