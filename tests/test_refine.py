"""ECC refinement (direction, recovery, pyramid, guard) and the feature-based init."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from ihn_cli import geometry as geo
from ihn_cli import refine as rf
from ihn_cli.api import Aligner
from ihn_cli.model import PRESETS


def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """``(h, w, 3)`` uint8 RGB: random noise blurred at two scales (detail for ECC and SIFT)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w, 3), np.float32)
    for sigma, weight in ((1.5, 0.6), (5.0, 1.0)):
        acc += weight * cv2.GaussianBlur(rng.random((h, w, 3), dtype=np.float32), (0, 0), sigma)
    lo, hi = np.percentile(acc, (1, 99))
    return np.clip((acc - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8)


def pair_with(H, h: int, w: int, seed: int = 0):
    """A target texture and the source that ``H`` (tgt_H_src) maps onto it: ``src(p) = tgt(H p)``."""
    tgt = texture(h, w, seed)
    src = cv2.warpPerspective(tgt, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
    return src, tgt


def moved(H, r: float, w: int, h: int, seed: int = 1):
    """``H`` with every corner moved ``r`` px in a random direction (start error exactly ``r``)."""
    rng = np.random.default_rng(seed)
    c = geo.image_corners(h, w)
    a = rng.uniform(0, 2 * np.pi, 4)
    return geo.dlt(c, geo.project(H, c) + r * np.c_[np.cos(a), np.sin(a)])


# A proper, clearly projective H for a 160 x 120 pair.
W_, H_ = 160, 120
H_TRUE = geo.disp_to_H(np.array([[4.0, -3.0], [-5.0, 2.0], [3.0, 6.0], [-2.0, -4.0]]), H_, W_)


def test_ecc_direction_and_recovery_from_a_perturbed_start():
    src, tgt = pair_with(H_TRUE, H_, W_)
    # The convention itself: OpenCV's warp with the source as template maps source -> target.
    _, Wm = cv2.findTransformECC(cv2.cvtColor(src, cv2.COLOR_RGB2GRAY).astype(np.float32),
                                 cv2.cvtColor(tgt, cv2.COLOR_RGB2GRAY).astype(np.float32),
                                 moved(H_TRUE, 2.0, W_, H_).astype(np.float32), cv2.MOTION_HOMOGRAPHY,
                                 (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6), None, 1)
    assert geo.corner_error(Wm.astype(np.float64), H_TRUE, H_, W_) < 0.05
    for r in (2.0, 3.0):
        start = moved(H_TRUE, r, W_, H_)
        assert geo.corner_error(start, H_TRUE, H_, W_) == pytest.approx(r)
        res = rf.refine_ecc(src, tgt, start)
        assert res.refined and res.status == "ok", res.detail
        assert geo.corner_error(res.tgt_H_src, H_TRUE, H_, W_) < 0.05
        moved_by = geo.overlap_shift(start, H_TRUE, (W_, H_), (W_, H_))
        assert res.ncc_after > res.ncc_before and res.shift_px == pytest.approx(moved_by, abs=0.1)
        assert res.levels == 1 and res.tgt_H_src[2, 2] == 1.0


def test_pyramid_recovers_a_large_start_error_at_full_size():
    w, h = 640, 480
    H = geo.disp_to_H(np.array([[30.0, -20.0], [-25.0, 15.0], [20.0, 30.0], [-15.0, -25.0]]), h, w)
    src, tgt = pair_with(H, h, w, seed=3)
    start = moved(H, 12.0, w, h)  # 2.4 px of the 128 frame
    res = rf.refine_ecc(src, tgt, start)
    assert res.status == "ok" and res.levels == 3  # 640 -> 320 -> 160
    assert geo.corner_error(res.tgt_H_src, H, h, w) < 0.1
    # Capped working size: the answer is still in the images' own pixels.
    capped = rf.refine_ecc(src, tgt, start, max_side=320)
    assert capped.status == "ok" and capped.levels == 2
    assert geo.corner_error(capped.tgt_H_src, H, h, w) < 0.3


def test_pyramid_factors_and_gray_cap():
    assert rf.pyramid_factors(1024) == [0.25, 0.5, 1.0]
    assert rf.pyramid_factors(320) == [0.5, 1.0]
    assert rf.pyramid_factors(128) == [1.0]
    g, f = rf.gray_float(np.zeros((1000, 2000, 3), np.uint8))
    assert g.shape == (1000, 2000) and f == 1.0 and g.dtype == np.float32
    g, f = rf.gray_float(np.zeros((1000, 2000, 3), np.uint8), 1024)
    assert g.shape == (512, 1024) and f == pytest.approx(1024 / 2000)


def test_guard_keeps_the_start_when_ecc_fails_on_a_flat_image():
    flat = np.full((H_, W_, 3), 128, np.uint8)
    start = moved(H_TRUE, 2.0, W_, H_)
    res = rf.refine_ecc(flat, flat, start)
    assert not res.refined and res.status == "failed"
    assert res.detail.startswith("ECC raised")
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(start))


def test_guard_diverged_and_worse(monkeypatch):
    src, tgt = pair_with(H_TRUE, H_, W_)
    start = moved(H_TRUE, 3.0, W_, H_)
    res = rf.refine_ecc(src, tgt, start, max_shift_px=1.0)  # the true answer is 3 px away
    assert res.status == "diverged" and not res.refined
    assert res.detail == f"the overlap moved {res.shift_px:.1f} px (limit 1.0 px)"
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(start))
    # The default limit: 8 px of the 128 frame, scaled to the target's long side.
    far = moved(H_TRUE, 20.0, W_, H_)
    monkeypatch.setattr(cv2, "findTransformECC", lambda *a: (0.9, H_TRUE.astype(np.float32)))
    res = rf.refine_ecc(src, tgt, far)
    assert res.status == "diverged" and "(limit 10.0 px)" in res.detail

    # An "answer" that lowers the agreement (ECC pushed further away from the truth).
    worse = moved(H_TRUE, 4.0, W_, H_, seed=5).astype(np.float32)
    monkeypatch.setattr(cv2, "findTransformECC", lambda *a: (0.5, worse))
    res = rf.refine_ecc(src, tgt, H_TRUE)
    assert res.status == "worse" and not res.refined and res.ncc_after < res.ncc_before
    np.testing.assert_array_equal(res.tgt_H_src, geo.normalize(H_TRUE))
    # A mirror image is refused as degenerate.
    mirror = np.array([[-1, 0, W_ - 1], [0, 1, 0], [0, 0, 1]], np.float32)
    monkeypatch.setattr(cv2, "findTransformECC", lambda *a: (0.5, mirror))
    assert rf.refine_ecc(src, tgt, H_TRUE).status == "failed"


# ----------------------------------------------------------------------------------------------
# feature-based init

S = 200
# np.rot90 (counter-clockwise): output pixel (x', y') shows the input at (W-1-y', x'), i.e. a source
# pixel (x, y) lands at (y, W-1-x).
ROT90 = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, S - 1.0], [0.0, 0.0, 1.0]])


def test_feature_init_recovers_a_90_degree_rotation():
    src = texture(S, S, seed=4)
    tgt = np.ascontiguousarray(np.rot90(src))
    est = rf.feature_init(src, tgt)
    assert est.confident and est.inliers >= rf.FEATURE_MIN_INLIERS and est.matches >= est.inliers
    assert geo.corner_error(est.tgt_H_src, ROT90, S, S) < 0.5
    # In the network's frame that is a corner motion of ~127 px: far beyond the training range.
    assert rf.model_frame_motion(est.tgt_H_src, (S, S), (S, S)) == pytest.approx(127, abs=1)
    pre, info = rf.choose_init(est, "auto", (S, S), (S, S))
    assert info["used"] == "features" and info["inliers"] == est.inliers
    np.testing.assert_array_equal(pre, est.tgt_H_src)
    orb = rf.feature_init(src, tgt, kind="orb")
    assert orb.confident and geo.corner_error(orb.tgt_H_src, ROT90, S, S) < 1.0


def test_feature_init_on_flat_images_and_choose_init():
    flat = np.full((64, 64, 3), 90, np.uint8)
    est = rf.feature_init(flat, flat)
    assert est.tgt_H_src is None and not est.confident
    assert rf.choose_init(est, "features", (64, 64), (64, 64)) == (
        None, {"mode": "features", "used": "identity", "inliers": 0, "motion_px": None})
    # A small motion: "auto" keeps the identity, "features" uses it anyway.
    small = rf.FeatureEstimate(geo.disp_to_H(np.full((4, 2), 2.0), 64, 64), 50, 40, True)
    pre, info = rf.choose_init(small, "auto", (64, 64), (64, 64))
    assert pre is None and info["used"] == "identity" and info["motion_px"] == pytest.approx(4.0)
    pre, info = rf.choose_init(small, "features", (64, 64), (64, 64))
    assert info["used"] == "features" and pre is small.tgt_H_src


class Constant(nn.Module):
    """Stands in for the network: the same model-frame H for every item; records the batch sizes."""

    def __init__(self, H=np.eye(3)):
        super().__init__()
        self.H, self.batches = torch.as_tensor(np.asarray(H, np.float32)), []

    def forward(self, src, tgt, iters=6, scales=None):
        self.batches.append(src.shape[0])
        B = src.shape[0]
        return {"H": self.H.expand(B, 3, 3).clone(), "disp": torch.zeros(B, 4, 2), "disps": [], "mask": None}


@pytest.mark.slow
def test_aligner_init_features_prewarps_and_composes():
    src = texture(S, S, seed=4)
    tgt = np.ascontiguousarray(np.rot90(src))
    al = Aligner(Constant(), dict(PRESETS["ihn-1s"]), device="cpu")
    # The network (identity here) sees the pre-warped pair; the answer is its H composed with the start.
    res = al.align(src, tgt, init="features", confidence="none")
    assert res.init["used"] == "features" and res.init["mode"] == "features"
    assert geo.corner_error(res.tgt_H_src, ROT90, S, S) < 0.5
    assert al.align(src, tgt, init="identity").init == {"mode": "identity", "used": "identity", "inliers": None,
                                                      "motion_px": None}
    # With the identity start the same network is 127 px off; the default refinement, refused that
    # start, starts again from SIFT (and the other retry starts).
    assert geo.corner_error(al.align(src, tgt, refine="none").tgt_H_src, ROT90, S, S) > 100
    res = al.align(src, tgt)
    assert res.refined and res.refine_detail.startswith("from the features")
    assert geo.corner_error(res.tgt_H_src, ROT90, S, S) < 0.5
    # Refinement on top, and auto on a small motion keeps the identity.
    res = al.align(src, tgt, init="auto", refine="ecc")
    assert res.init["used"] == "features" and res.refine_status == "ok"
    assert geo.corner_error(res.tgt_H_src, ROT90, S, S) < 0.05
    shifted = np.ascontiguousarray(np.roll(src, 2, axis=1))
    res = al.align(src, shifted, init="auto", refine="ecc")
    assert res.init["used"] == "identity" and res.init["motion_px"] < 24
    np.testing.assert_allclose(geo.project(res.tgt_H_src, [[100.0, 100.0]]), [[102.0, 100.0]], atol=0.05)


def test_aligner_refine_options_and_errors():
    src, tgt = pair_with(H_TRUE, H_, W_)
    al = Aligner(Constant(), dict(PRESETS["ihn-1s"]), device="cpu")
    none = al.align(src, tgt, refine="none")
    assert none.refined is False and none.refine_status == "off"
    res = al.align(src, tgt, refine="ecc")  # identity start, ~4 px off: ECC converges
    assert res.refined and res.refine_status == "ok" and res.refine_detail.startswith("ncc ")
    assert geo.corner_error(res.tgt_H_src, H_TRUE, H_, W_) < 0.05
    batch = al.align_batch([(src, tgt), (tgt, tgt)], refine="ecc")
    np.testing.assert_allclose(batch[0].tgt_H_src, res.tgt_H_src, atol=1e-9)
    from ihn_cli.errors import InputError

    with pytest.raises(InputError, match="^unknown refine 'fast'"):
        al.align(src, tgt, refine="fast")
    with pytest.raises(InputError, match="^unknown init 'sift'"):
        al.align(src, tgt, init="sift")


def test_ecc_ignores_what_the_mov_mask_marks_as_moving():
    src, tgt = pair_with(H_TRUE, H_, W_)
    # A "moving object": a foreign patch pasted over a large part of the source only.
    src = src.copy()
    src[10:90, 20:110] = texture(80, 90, seed=9)
    mask = np.ones((H_, W_), np.float32)
    mask[10:90, 20:110] = 0.0
    start = moved(H_TRUE, 2.0, W_, H_)
    plain = rf.refine_ecc(src, tgt, start)
    masked = rf.refine_ecc(src, tgt, start, src_mask=mask)
    e_plain = geo.corner_error(plain.tgt_H_src, H_TRUE, H_, W_)
    e_masked = geo.corner_error(masked.tgt_H_src, H_TRUE, H_, W_)
    assert masked.refined and e_masked < 0.1, masked.detail
    assert e_masked < 0.5 * e_plain
    # An all-zero mask says nothing: the same as no mask.
    none = rf.refine_ecc(src, tgt, start, src_mask=np.zeros((H_, W_), np.float32))
    np.testing.assert_allclose(none.tgt_H_src, plain.tgt_H_src)


def test_the_guard_measures_the_overlap_not_corners_far_outside_the_target():
    # The source sees three times as much as the target (a scene shrunk 3x); the target is the
    # scene's middle at full size: the source's corners land far outside the target.
    scene = texture(360, 480, seed=5)
    tgt = np.ascontiguousarray(scene[120:240, 160:320])
    src = cv2.resize(scene, (160, 120), interpolation=cv2.INTER_AREA)
    truth = np.array([[3.0, 0, 1 - 160.0], [0, 3.0, 1 - 120.0], [0, 0, 1]])
    c, s = np.cos(0.01), np.sin(0.01)
    about_centre = np.array([[c, -s, 79.5 - c * 79.5 + s * 59.5], [s, c, 59.5 - s * 79.5 - c * 59.5], [0, 0, 1]])
    start = truth @ about_centre
    assert geo.corner_shift(start, truth, (160, 120)) > 2.5  # the old guard's measure: "diverged"
    assert geo.overlap_shift(start, truth, (160, 120), (160, 120)) < 1.5
    res = rf.refine_ecc(src, tgt, start, max_shift_px=2.0)
    assert res.refined and res.status == "ok", res.detail
    assert res.detail.endswith(f"the overlap moved up to {res.shift_px:.2f} px")
    grid = np.stack(np.meshgrid(np.linspace(55, 105, 6), np.linspace(42, 78, 6)), -1).reshape(-1, 2)
    assert np.abs(geo.project(res.tgt_H_src, grid) - geo.project(truth, grid)).max() < 0.3
