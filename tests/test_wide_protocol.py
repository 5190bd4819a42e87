"""The wide-baseline pairs (ihn_cli.evaluate.wide_protocol), their point error, the head-to-head
counts, ASIFT, and ``ihn compare --protocol wide``."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from cli_support import ihn

from ihn_cli import geometry as geo
from ihn_cli.evaluate import baselines as B
from ihn_cli.evaluate import metrics as M
from ihn_cli.evaluate import wide_protocol as wp
from ihn_cli.evaluate.pairs import random_texture


@pytest.fixture(scope="module")
def photos():
    return [random_texture(300, 420, seed=7), random_texture(240, 320, seed=8)]


def _gray(img):
    return cv2.GaussianBlur(cv2.cvtColor(img.astype(np.float32), cv2.COLOR_RGB2GRAY), (0, 0), 2)


def test_wide_pairs_are_deterministic_within_their_ranges_and_their_truth_holds(photos):
    a = wp.wide_pairs(photos, 4, seed=5)
    b = wp.wide_pairs(photos, 4, seed=5)
    for x, y in zip(a[0] + a[1] + a[4], b[0] + b[1] + b[4]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[2], b[2])
    assert a[3] == b[3] and a[5] == b[5]
    other = wp.wide_pairs(photos, 4, seed=6)
    assert not np.allclose(other[2], a[2])
    sizes = {(200, 280, 3), (160, 213, 3)}
    for src, tgt, H_gt, points, view in zip(a[0], a[1], a[2], a[4], a[5]):
        assert src.shape == tgt.shape and src.shape in sizes and src.dtype == np.uint8
        h, w = src.shape[:2]
        assert abs(view["rotation_deg"]) <= 180 and 1 / 3 - 1e-3 <= view["zoom"] <= 3 + 1e-3
        assert 0 <= view["tilt_deg"] <= 60 and 0.25 <= view["shift"] <= 0.6
        shares = sorted(wp.overlap_shares(H_gt, (w, h)))
        assert shares[1] >= 0.3 and shares[0] >= 0.05
        assert geo.is_proper(H_gt, (w, h))
        # The error's points: inside the source, and sent by the truth inside the target.
        assert len(points) >= 16
        on_tgt = geo.project(H_gt, points)
        for p, size in ((points, (w, h)), (on_tgt, (w, h))):
            assert np.all((p >= -0.5) & (p <= np.array(size) - 0.5))
        # The truth maps the source onto the target: the warped source matches the target where it lands,
        # and no longer matches it shifted by a few pixels.
        warped = cv2.warpPerspective(src, H_gt, (w, h)).astype(np.float32)
        inside = cv2.erode(cv2.warpPerspective(np.ones((h, w), np.float32), H_gt, (w, h)), np.ones((7, 7))) > 0.999
        right = np.corrcoef(_gray(warped)[inside], _gray(tgt)[inside])[0, 1]
        shifted = np.corrcoef(_gray(warped)[inside], np.roll(_gray(tgt), 6, axis=1)[inside])[0, 1]
        assert right > 0.5 and right > shifted + 0.1, view
    # Far-apart views: the source's corners move by at least a quarter of the size on average.
    moves = [np.linalg.norm(geo.project(H, geo.image_corners(s.shape[0], s.shape[1]))
                            - geo.image_corners(s.shape[0], s.shape[1]), axis=1).mean() / max(s.shape[:2])
             for s, H in zip(a[0], a[2])]
    assert min(moves) > 0.2


def test_wide_pairs_need_photos():
    with pytest.raises(ValueError):
        wp.wide_pairs([], 1, seed=0)


def test_point_errors_and_head_to_head_by_hand():
    shift = np.array([[1, 0, 3], [0, 1, 4], [0, 0, 1]], np.float64)
    points = [np.array([[0.0, 0.0], [10.0, 5.0]]), np.array([[1.0, 1.0]])]
    e = M.point_errors(np.stack([np.eye(3), shift]), np.stack([shift, shift]), points)
    np.testing.assert_allclose(e, [5.0, 0.0])
    errors = {"ihn": [0.5, 12.0, 4.0, 20.0], "sift": [2.0, 1.0, 50.0, 30.0], "other": [9.0, 9.0, 2.0, 40.0]}
    got = M.head_to_head(errors, ["sift"])
    assert got["ihn"] == {"over_10px": 2, "lost": 1, "missed": 1}  # pair 1: SIFT solves it, ihn is over 10
    assert got["sift"] == {"over_10px": 2, "lost": 0, "missed": 1}  # pair 2: "other" solves it
    assert got["other"] == {"over_10px": 1, "lost": 2, "missed": 0}


def test_asift_solves_a_strong_tilt_that_sift_does_not():
    plane = random_texture(320, 320, seed=3)
    w = h = 128
    c = wp._T(-(w - 1) / 2, -(h - 1) / 2)
    photo_H_tgt = wp._T(159.5, 159.5) @ c
    photo_H_src = np.linalg.inv(np.linalg.inv(c) @ wp._R(40) @ wp._tilt(68, 30, 4 * w) @ wp._T(-159.5, -159.5))
    src = cv2.warpPerspective(plane, photo_H_src, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
    tgt = cv2.warpPerspective(plane, photo_H_tgt, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    H_gt = geo.normalize(np.linalg.inv(photo_H_tgt) @ photo_H_src)
    points = [wp.overlap_points(H_gt, (w, h))]
    assert B.sift_magsac(src, tgt) is None
    est = B.asift_magsac(src, tgt)
    assert est is not None and M.point_errors(est[None], H_gt[None], points)[0] < 3.0


def test_compare_protocol_wide_table_and_json(tmp_path, photos):
    for i, p in enumerate(photos[1:]):
        cv2.imwrite(str(tmp_path / f"p{i}.png"), p[:, :, ::-1])
    plot = tmp_path / "cdf.png"
    r = ihn(["compare", tmp_path, "--protocol", "wide", "--pairs", 2, "--seed", 3, "--methods", "sift,magsac",
             "--plot", plot, "--format", "json"], env={"COLUMNS": "120"})
    assert r.exit_code == 0, r.stderr
    assert cv2.imread(str(plot)).shape == (800, 1200, 3)
    rec = json.loads(r.stdout)
    assert rec["protocol"] == "wide" and rec["pairs"] == 2 and rec["seed"] == 3 and rec["error"] == "overlap grid"
    assert [v["name"] for v in rec["views"]] == ["photo 0 pair 0", "photo 0 pair 1"]
    lines = r.stderr.splitlines()
    assert " ".join(r.stderr.split()).startswith(
        f"2 wide-baseline pairs from {tmp_path}: 213x160 to 213x160, rotation up to 180 deg, zoom 1/3-3, tilt up to "
        "60 deg, shift 25-60 %, seed 3; error on a grid of the overlap ")
    head = next(line for line in lines if "MACE" in line)
    assert head.split() == ["method", "pipeline", "MACE", "median", "<1px", "<3px", ">10px", "lost", "missed", "s/pair"]
    for m, label in zip(rec["methods"], ["SIFT+RANSAC", "SIFT+MAGSAC++"]):
        assert m["label"] == label and len(m["ace"]) == 2
        e = np.array(m["ace"])
        row = next(line for line in lines if line.strip().startswith(label + " "))
        assert row.split()[1] == "-"  # no pipeline around a baseline
        cells = row.split()[2:]
        assert cells[:2] == [f"{e.mean():.2f}", f"{np.median(e):.2f}"]
        assert cells[2:5] == [str(np.sum(e < 1)), str(np.sum(e < 3)), str(np.sum(e > 10))]
        assert cells[5:7] == [str(m["lost"]), str(m["missed"])] and m["over_10px"] == int(np.sum(e > 10))
    assert " ".join(r.stderr.split()).endswith("lost: pairs a baseline has under 3 px and the method not; missed: "
                                               "pairs over 10 px that some method has under 3 px")


@pytest.mark.slow
def test_bench_size_times_the_default_pipeline_next_to_magsac(tmp_path, photos):
    from cli_support import make_weights

    from ihn_cli.pipeline import DEFAULT

    weights = tmp_path / "tiny.pt"
    make_weights(weights)
    cv2.imwrite(str(tmp_path / "p.png"), photos[1][:, :, ::-1])
    for protocol in ("fullres", "wide"):
        r = ihn(["bench", "--weights", weights, "--size", "200x150", "--protocol", protocol, "--pairs", 2,
                 "--warmup", 0, "--images", tmp_path, "--threads", 1, "--device", "cpu", "--format", "json"],
                env={"COLUMNS": "120"})
        assert r.exit_code == 0, r.stderr
        rec = json.loads(r.stdout)
        f = rec["size_bench"]
        assert rec["protocol"] == protocol and rec["pairs"] == 2 and rec["threads"]["opencv"] == 1
        assert rec["pipeline"] == f"{DEFAULT.describe()}, confidence {DEFAULT.confidence}"  # what ihn align runs
        assert f["size"] == [200, 150] and f["pairs"] == 2 and len(f["errors_px"]) == 2
        assert 0 < f["seconds"]["min"] <= f["seconds"]["median"] <= f["seconds"]["p90"]
        b = f["baseline"]
        assert b["label"] == "SIFT+MAGSAC++" and len(b["errors_px"]) == 2
        assert f["ratio"]["median"] == pytest.approx(f["seconds"]["median"] / b["seconds"]["median"], rel=1e-2)
        head = next(line for line in r.stderr.splitlines() if "median s" in line)
        assert head.split() == ["method", "median", "s", "p90", "s", "min", "s", "median", "px", "<", "3", "px"]
        assert "default pipeline time / SIFT+MAGSAC++ time: median" in r.stderr
    bad = ihn(["bench", "--size", "200x150", "--fullres", "200x150"])
    assert bad.exit_code == 2 and "mutually exclusive" in bad.stderr
    bad = ihn(["bench", "--protocol", "wide"])
    assert bad.exit_code == 2 and "--protocol goes with --size: fullres or wide" in bad.stderr
