"""``ihn_cli.evaluate``: metrics on hand-computed cases, the OpenCV baselines on a known homography,
ground-truth readers, failure accounting, the stage timer and the ACE plot."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from ihn_cli import confidence as conf
from ihn_cli import data as D
from ihn_cli import evaluate as E
from ihn_cli.features import fit_homography
from ihn_cli.errors import EstimateError, InputError, MatrixError, ModelError

# --------------------------------------------------------------------------------------------
# metrics


def test_corner_errors_identity_and_translation():
    eye = np.eye(3)
    shift = np.array([[1, 0, 3], [0, 1, 4], [0, 0, 1]], np.float64)  # every corner off by (3, 4)
    errs = E.corner_errors([eye, shift, eye], [eye, eye, shift], (128, 128))
    np.testing.assert_allclose(errs, [0.0, 5.0, 5.0], atol=1e-12)


def test_corner_errors_by_hand_with_per_pair_sizes():
    # A 2x scale about the origin moves the corners of a w x h source by 0, w-1, |(w-1, h-1)|, h-1.
    scale = np.diag([2.0, 2.0, 1.0])
    errs = E.corner_errors([scale, scale], [np.eye(3)] * 2, [(4, 4), (5, 3)])
    np.testing.assert_allclose(errs[0], (0 + 3 + np.hypot(3, 3) + 3) / 4)
    np.testing.assert_allclose(errs[1], (0 + 4 + np.hypot(4, 2) + 2) / 4)


def test_summarize_hand_list():
    s = E.summarize([0.5, 1.0, 2.0, 4.0, 10.0], failures=1, seconds=0.5)
    assert s["n"] == 5 and s["failures"] == 1
    assert s["mace"] == pytest.approx(3.5)
    assert s["median"] == pytest.approx(2.0)
    assert s["p90"] == pytest.approx(7.6)  # linear: 4 + 0.6 * (10 - 4)
    assert s["under_1px"] == pytest.approx(0.2)  # strictly below: 1.0 does not count
    assert s["under_3px"] == pytest.approx(0.6)
    assert s["ms_per_pair"] == pytest.approx(100.0)
    assert E.summarize([1.0])["ms_per_pair"] is None


# --------------------------------------------------------------------------------------------
# baselines


def _texture(size: int, seed: int = 0) -> np.ndarray:
    """Random texture: noise blurred at two scales, stretched to uint8 RGB (independent of the code under test)."""
    rng = np.random.default_rng(seed)
    a = cv2.GaussianBlur(rng.random((size, size, 3), dtype=np.float32), (0, 0), 2.0)
    b = cv2.GaussianBlur(rng.random((size, size, 3), dtype=np.float32), (0, 0), 6.0)
    x = a + 2 * b
    x = (x - x.min()) / (x.max() - x.min())
    return (x * 255).astype(np.uint8)


def _known_pair(size: int = 256, margin: int = 64, rho: float = 16.0, seed: int = 0):
    """``(src, tgt, tgt_H_src)``: src pixel x shows tgt at ``H x``; both cut from a larger texture (no borders)."""
    big = _texture(size + 2 * margin, seed)
    tgt = big[margin : margin + size, margin : margin + size].copy()
    rng = np.random.default_rng(seed + 1)
    c = np.float32([[0, 0], [size - 1, 0], [size - 1, size - 1], [0, size - 1]])
    H = cv2.getPerspectiveTransform(c, c + rng.uniform(-rho, rho, (4, 2)).astype(np.float32))
    T = np.array([[1, 0, margin], [0, 1, margin], [0, 0, 1]], np.float64)
    src = cv2.warpPerspective(big, T @ H, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return src, tgt, H / H[2, 2]


@pytest.mark.parametrize("name", ["sift", "orb", "magsac"])
def test_baseline_recovers_a_known_homography(name):
    src, tgt, H = _known_pair()
    est = E.BASELINES[name](src, tgt)
    assert est is not None and est.shape == (3, 3) and est[2, 2] == pytest.approx(1.0)
    assert E.corner_errors([est], [H], (256, 256))[0] < 1.0
    # The opposite direction is the inverse: the convention is tgt_H_src, not src_H_tgt.
    back = E.BASELINES[name](tgt, src)
    assert E.corner_errors([back], [np.linalg.inv(H)], (256, 256))[0] < 1.0


def _shift_H(dx: float, dy: float) -> np.ndarray:
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]], np.float64)


def test_baseline_on_a_flat_image_fails_and_counts_as_identity():
    flat = np.full((128, 128, 3), 128, np.uint8)
    assert E.sift_ransac(flat, flat) is None
    pairs = E.PairSet([flat], [flat], _shift_H(3, 3)[None], ["flat"])
    H, failed, seconds = E.run_method(E.resolve_method("sift"), pairs)
    np.testing.assert_array_equal(H[0], np.eye(3))
    assert failed.tolist() == [True] and seconds >= 0
    res = E.evaluate_methods([E.resolve_method("sift")], pairs)[0]
    assert res["failures"] == 1 and res["mace"] == pytest.approx(np.hypot(3, 3))  # identity vs a (3, 3) shift


def test_baseline_model_through_the_horizon_is_refused():
    # w = 1 - 0.01 x: the matches (x <= 60) are fine, but the source's right half goes through the horizon.
    H = np.array([[1, 0, 0], [0, 1, 0], [-0.01, 0, 1]], np.float64)
    rng = np.random.default_rng(0)
    src_pts = np.c_[rng.uniform(0, 60, 50), rng.uniform(0, 127, 50)].astype(np.float32)
    tgt_pts = cv2.perspectiveTransform(src_pts[None].astype(np.float64), H)[0].astype(np.float32)
    assert fit_homography((src_pts, tgt_pts), (64, 64))[0] is not None  # a 64 px wide source is in front
    assert fit_homography((src_pts, tgt_pts), (128, 128))[0] is None


class _FakeAligner:
    """An aligner that answers a 2 px shift, or a degenerate-estimate error for a non-black source."""

    iters = 6

    def align_batch(self, pairs, **kw):
        class R:
            tgt_H_src = _shift_H(2, 0)

        return [EstimateError("degenerate") if s.max() > 0 else R() for s, _ in pairs]


def test_ihn_estimate_error_is_a_failure_scored_as_identity():
    black, white = np.zeros((128, 128, 3), np.uint8), np.full((128, 128, 3), 255, np.uint8)
    srcs = [black, white, black, white]
    pairs = E.PairSet(srcs, [black] * 4, np.tile(_shift_H(2, 0), (4, 1, 1)), [f"p{i}" for i in range(4)])
    res = E.evaluate_methods([E.Method("fake", "fake", aligner=_FakeAligner())], pairs, batch_size=3)[0]
    assert res["failures"] == 2 and res["ace"] == [0.0, 2.0, 0.0, 2.0]
    assert res["kind"] == "ihn" and res["batch_size"] == 3 and res["iters"] == 6
    # Per pair, what ihn align would report of the answer: black images agree with nothing.
    assert res["score"][1] is None and res["status"][1] is None and len(res["score"]) == 4
    assert res["score"][0] < conf.OK_SCORE and res["status"][0] == conf.status(res["score"][0]) != "ok"


def test_unknown_and_duplicate_methods():
    with pytest.raises(ModelError, match="unknown method 'foo'"):
        E.resolve_methods("sift,foo")
    with pytest.raises(InputError, match="given twice"):
        E.resolve_methods("sift,sift")
    with pytest.raises(InputError, match="no methods"):
        E.resolve_methods(" , ")
    assert [m.label for m in E.resolve_methods("sift,orb,magsac")] == ["SIFT+RANSAC", "ORB+RANSAC", "SIFT+MAGSAC++"]


# --------------------------------------------------------------------------------------------
# pairs and ground truth


def test_synthetic_pairs_are_the_papers_protocol():
    images = [E.random_texture(240, 320, seed=3)]
    ps = E.synthetic_pairs(images, 2, seed=7, rho=20)
    src, tgt, disp = D.eval_pairs(images, 2, 7, D.PairOptions(rho=20))
    assert len(ps) == 2 and ps.src[0].shape == (128, 128, 3) and ps.src[0].dtype == np.uint8
    np.testing.assert_array_equal(ps.src[1], (src[1].transpose(1, 2, 0) * 255).round().astype(np.uint8))
    np.testing.assert_array_equal(ps.tgt[0], (tgt[0].transpose(1, 2, 0) * 255).round().astype(np.uint8))
    c = np.float32([[0, 0], [127, 0], [127, 127], [0, 127]])
    ref = cv2.getPerspectiveTransform(c, c + disp[0])
    np.testing.assert_allclose(ps.H_gt[0], ref / ref[2, 2], atol=1e-6)
    assert ps.info == {"protocol": "synthetic", "rho": 20.0, "size": 128, "pairs_per_image": 2, "seed": 7, "images": 1,
                       "moving_objects": False}
    with pytest.raises(InputError, match="cannot make pairs"):
        E.synthetic_pairs(images, 1, seed=0, rho=60)


def test_synthetic_pairs_with_moving_objects_change_only_the_source():
    images = [E.random_texture(240, 320, seed=3), np.zeros((240, 320, 3), np.uint8)]  # donor: black patches
    plain = E.synthetic_pairs(images, 2, seed=7, rho=20)
    mov = E.synthetic_pairs(images, 2, seed=7, rho=20, moving_objects=True)
    assert mov.info["moving_objects"] is True
    np.testing.assert_array_equal(mov.tgt[0], plain.tgt[0])
    np.testing.assert_array_equal(mov.H_gt, plain.H_gt)
    pasted = np.all(mov.src[0] == 0, axis=-1) & ~np.all(plain.src[0] == 0, axis=-1)
    assert 0.01 < pasted.mean() < 0.5  # 1-3 ellipses of 1/8..1/3 of the side


H_REF = np.array([[0.9, 0.05, 12.5], [-0.04, 1.1, -7.25], [1e-4, -2e-4, 1.0]])


def test_read_filestorage_xml_and_yaml(tmp_path):
    xml = tmp_path / "h.xml"
    fs = cv2.FileStorage(str(xml), cv2.FILE_STORAGE_WRITE)
    fs.write("Homography_matrix", H_REF * 2.0)  # any scale; any node name when it is the only 3x3
    fs.write("note", "from a test")
    fs.release()
    np.testing.assert_allclose(E.read_homography(xml), H_REF, rtol=1e-12)

    yml = tmp_path / "two.yml"
    fs = cv2.FileStorage(str(yml), cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.eye(3) * 500)
    fs.write("H", H_REF)
    fs.release()
    np.testing.assert_allclose(E.read_homography(yml), H_REF, rtol=1e-12)

    seq = tmp_path / "seq.yaml"
    seq.write_text("%YAML:1.0\n---\nH: [" + ", ".join(repr(float(v)) for v in H_REF.ravel()) + "]\n")
    np.testing.assert_allclose(E.read_homography(seq), H_REF, rtol=1e-12)

    ambiguous = tmp_path / "amb.yml"
    fs = cv2.FileStorage(str(ambiguous), cv2.FILE_STORAGE_WRITE)
    fs.write("A", np.eye(3))
    fs.write("B", np.eye(3))
    fs.release()
    with pytest.raises(MatrixError, match="several 3x3 matrices"):
        E.read_homography(ambiguous)
    none = tmp_path / "none.xml"
    fs = cv2.FileStorage(str(none), cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.eye(4))
    fs.release()
    with pytest.raises(MatrixError, match="no 3x3 matrix"):
        E.read_homography(none)
    broken = tmp_path / "broken.xml"
    broken.write_text("<?xml version='1.0'?><opencv_storage><H>1 2</H")
    with pytest.raises(MatrixError, match="not a valid OpenCV FileStorage"):
        E.read_homography(broken)


def test_read_plain_text_and_json(tmp_path):
    oxford = tmp_path / "H1to2p"  # Oxford's layout: three rows, no extension
    oxford.write_text("\n".join("   ".join(f"{v:.10e}" for v in row) for row in H_REF * 3.0) + "\n")
    np.testing.assert_allclose(E.read_homography(oxford), H_REF, rtol=1e-9)

    rec = tmp_path / "gt.json"
    rec.write_text(json.dumps({"homography": H_REF.tolist(), "source_size": [320, 240]}))
    np.testing.assert_allclose(E.read_homography(rec), H_REF)
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(H_REF.tolist()))
    np.testing.assert_allclose(E.read_homography(bare), H_REF)

    short = tmp_path / "short.txt"
    short.write_text("1 0 0\n0 1 0\n0 0\n")
    with pytest.raises(MatrixError, match="9 numbers.*found 8"):
        E.read_homography(short)
    singular = tmp_path / "sing.txt"
    singular.write_text("1 2 3 2 4 6 0 0 1")
    with pytest.raises(MatrixError, match="singular"):
        E.read_homography(singular)
    nofield = tmp_path / "x.json"
    nofield.write_text('{"H": 1}')
    with pytest.raises(MatrixError, match='no "homography"'):
        E.read_homography(nofield)
    with pytest.raises(InputError, match="not found"):
        E.read_homography(tmp_path / "missing.txt")


def test_read_gt_list(tmp_path):
    src, tgt, H = _known_pair(size=96, margin=16, rho=6)
    cv2.imwrite(str(tmp_path / "a.png"), src[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "b.png"), tgt[:, :, ::-1])
    np.savetxt(tmp_path / "H_a_b", H)
    lst = tmp_path / "pairs.tsv"
    lst.write_text("# src\ttgt\tH\n\na.png\tb.png\tH_a_b\n")
    ps = E.read_gt_list(lst)
    assert len(ps) == 1 and ps.names == ["line 3"] and ps.src_wh == [(96, 96)]
    np.testing.assert_array_equal(ps.src[0], src)
    np.testing.assert_allclose(ps.H_gt[0], H, rtol=1e-12)
    lst.write_text("a.png\tb.png\n")
    with pytest.raises(InputError, match=r"pairs.tsv:1: expected SRC<TAB>TGT<TAB>H_FILE"):
        E.read_gt_list(lst)
    lst.write_text("a.png\tnope.png\tH_a_b\n")
    with pytest.raises(InputError, match=r"pairs.tsv:1: .*nope.png"):
        E.read_gt_list(lst)


# --------------------------------------------------------------------------------------------
# timing and the plot


def _tiny_aligner():
    from ihn_cli.api import Aligner
    from ihn_cli.model import PRESETS, build_model

    config = dict(PRESETS["ihn-1s"], dim=32, n1=16, n2=16, radius=2, iters=2, image_size=64)
    torch.manual_seed(0)
    return Aligner(build_model(config), config, name="tiny", device="cpu")


def test_stage_split_and_bench_on_a_tiny_network():
    aligner = _tiny_aligner()
    pairs = E.synthetic_pairs([E.random_texture()], 2, seed=0)
    split = E.stage_split(aligner, pairs)
    assert set(split) == {"encoder", "corr", "iters", "other", "total"}
    assert all(split[k] > 0 for k in ("encoder", "corr", "iters", "total"))
    assert split["encoder"] + split["iters"] < split["total"]
    # The hooks are gone afterwards.
    assert not aligner.model.encoder._forward_hooks and not aligner.model.est1._forward_pre_hooks

    res = E.run_bench(aligner, pairs, warmup=1, batch_size=2)
    assert res["fps"] == pytest.approx(1000.0 / res["latency_ms"]["mean"])
    assert res["latency_ms"]["min"] <= res["latency_ms"]["median"] <= res["latency_ms"]["p90"]
    assert res["batched"]["batch_size"] == 2 and res["batched"]["pairs"] == 2 and res["batched"]["pairs_per_s"] > 0
    assert res["peak_memory"]["what"] == "process peak RSS" and res["peak_memory"]["mib"] > 50
    assert res["baseline"]["method"] == "sift" and res["ratio"] == pytest.approx(res["fps"] / res["baseline"]["fps"])


def test_render_cdf_axes_and_curve_positions():
    img = E.render_cdf([("all at 1 px", [1.0] * 10), ("all at 10 px", [10.0] * 10)], size=(1200, 800))
    assert img.shape == (800, 1200, 3) and img.dtype == np.uint8
    assert (img[2, 2] == 255).all() and (img[-3, -3] == 255).all()  # white background
    # Plot area x 105..1170 spans log10 ACE -1..2: 1 px sits at 460, 10 px at 815; y 70..720 spans 1..0.
    blue, orange = np.array(E.PALETTE[0]), np.array(E.PALETTE[1])
    for x, colour in ((460, blue), (815, orange)):
        col = img[300:500, x - 2 : x + 3].reshape(-1, 3).astype(int)
        assert np.abs(col - colour).sum(axis=1).min() < 40, f"no curve at x={x}"
    # Left of its step, each curve lies on the bottom axis, not in the middle of the plot.
    mid = img[300:500, 300:320].reshape(-1, 3).astype(int)
    assert np.abs(mid - blue).sum(axis=1).min() > 100
