"""Geometry against OpenCV: DLT, projection, warping direction, frames, composition, corner error."""

import cv2
import numpy as np
import pytest
import torch

from ihn_cli import geometry as geo


def random_disp(rng, n, rho=32.0):
    return rng.uniform(-rho, rho, size=(n, 4, 2))


def test_corners_order_and_values():
    c = geo.image_corners(240, 320)
    np.testing.assert_array_equal(c, [[0, 0], [319, 0], [319, 239], [0, 239]])


def test_dlt_matches_getPerspectiveTransform():
    rng = np.random.default_rng(0)
    src = geo.image_corners(128, 128)
    for d in random_disp(rng, 5):
        dst = src + d
        ref = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
        np.testing.assert_allclose(geo.dlt(src, dst), ref, rtol=1e-6, atol=1e-8)


def test_dlt_batched_torch_float32_and_float64():
    rng = np.random.default_rng(1)
    d = random_disp(rng, 8)
    H64 = geo.disp_to_H(torch.tensor(d), 128, 128)
    H32 = geo.disp_to_H(torch.tensor(d, dtype=torch.float32), 128, 128)
    assert H64.dtype == torch.float64 and H32.dtype == torch.float32 and H32.shape == (8, 3, 3)
    np.testing.assert_allclose(H32.numpy(), H64.numpy(), rtol=1e-3, atol=1e-4)
    for i in range(8):
        ref = cv2.getPerspectiveTransform(geo.image_corners(128, 128).astype(np.float32),
                                          (geo.image_corners(128, 128) + d[i]).astype(np.float32))
        np.testing.assert_allclose(H64[i].numpy(), ref, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("h,w", [(96, 160), (160, 96), (3000, 4000)])
def test_closed_form_disp_to_H_matches_getPerspectiveTransform(h, w):
    # The torch path is a closed form (no 8x8 solve): same homography as OpenCV's, any frame shape.
    rng = np.random.default_rng(3)
    d = random_disp(rng, 6, rho=0.2 * min(h, w))
    H = geo.disp_to_H(torch.tensor(d), h, w)
    c = geo.image_corners(h, w)
    for i in range(6):
        ref = cv2.getPerspectiveTransform(c.astype(np.float32), (c + d[i]).astype(np.float32))
        # (OpenCV takes float32 points: entries near zero differ by ~1e-8, i.e. < 1e-4 px at x = 4000.)
        np.testing.assert_allclose(H[i].numpy(), ref, rtol=1e-5, atol=2e-8)
    np.testing.assert_allclose(geo.project(H, torch.tensor(c).expand(6, 4, 2)).numpy(), c + d, atol=1e-9 * max(h, w))
    single = geo.disp_to_H(torch.tensor(d[0], dtype=torch.float32), h, w)
    assert single.shape == (3, 3) and single.dtype == torch.float32
    np.testing.assert_allclose(geo.project(single.double(), torch.tensor(c)).numpy(), c + d[0], atol=2e-3 * max(h, w) / 128)


def test_disp_round_trip():
    rng = np.random.default_rng(2)
    d = random_disp(rng, 6)
    np.testing.assert_allclose(geo.H_to_disp(geo.disp_to_H(d, 96, 160), 96, 160), d, atol=1e-8)


def test_project_matches_perspectiveTransform():
    rng = np.random.default_rng(3)
    H = geo.disp_to_H(random_disp(rng, 1)[0], 128, 128)
    pts = rng.uniform(0, 128, size=(50, 2))
    ref = cv2.perspectiveTransform(pts[None].astype(np.float64), H)[0]
    np.testing.assert_allclose(geo.project(H, pts), ref, atol=1e-9)
    t = geo.project(torch.tensor(H)[None], torch.tensor(pts)[None])
    np.testing.assert_allclose(t[0].numpy(), ref, atol=1e-9)


def test_direction_matches_warpPerspective():
    """H maps a source pixel to the target pixel that cv2.warpPerspective(src, H) puts it at."""
    H = geo.disp_to_H(np.array([[3, 2], [-4, 5], [6, -3], [-2, -4]], float), 64, 64)
    src = np.zeros((64, 64), np.float32)
    src[20, 30] = 1.0  # (x, y) = (30, 20)
    out = cv2.warpPerspective(src, H, (64, 64), flags=cv2.INTER_LINEAR)
    y, x = np.unravel_index(np.argmax(out), out.shape)
    px = geo.project(H, np.array([[30.0, 20.0]]))[0]
    assert abs(x - px[0]) <= 0.5 and abs(y - px[1]) <= 0.5


def test_compose_and_invert():
    rng = np.random.default_rng(4)
    a, b = (geo.disp_to_H(d, 128, 128) for d in random_disp(rng, 2))
    pts = rng.uniform(0, 128, size=(10, 2))
    np.testing.assert_allclose(geo.project(geo.compose(a, b), pts), geo.project(a, geo.project(b, pts)), atol=1e-8)
    np.testing.assert_allclose(geo.compose(a, geo.invert(a)), np.eye(3), atol=1e-10)
    assert geo.invert(a)[2, 2] == pytest.approx(1.0)
    ta = torch.tensor(np.stack([a, b]))
    np.testing.assert_allclose(geo.invert(ta).numpy(), np.stack([geo.invert(a), geo.invert(b)]), atol=1e-10)


def test_frame_scale_matches_cv2_resize():
    """A point at pixel p of an image is at frame_scale(p) of the resized image (pixel-centre frame)."""
    img = np.zeros((60, 80), np.float32)
    img[30:34, 40:44] = 1.0  # centroid (41.5, 31.5)
    small = cv2.resize(img, (40, 30), interpolation=cv2.INTER_AREA)
    ys, xs = np.nonzero(small > 0)
    w = small[ys, xs]
    centroid = np.array([np.sum(xs * w) / w.sum(), np.sum(ys * w) / w.sum()])
    S = geo.frame_scale((80, 60), (40, 30))
    np.testing.assert_allclose(geo.project(S, np.array([[41.5, 31.5]]))[0], centroid, atol=1e-6)


def test_model_to_image_H_round_trip_and_meaning():
    rng = np.random.default_rng(5)
    Hm = geo.disp_to_H(random_disp(rng, 1, 10)[0], 128, 128)
    src_wh, tgt_wh = (300, 200), (150, 400)
    Hi = geo.model_to_image_H(Hm, src_wh, tgt_wh)
    # A source image pixel -> model frame -> model H -> target model frame -> target image pixel.
    p = np.array([[123.0, 45.0]])
    p_model = geo.project(geo.frame_scale(src_wh, (128, 128)), p)
    q_model = geo.project(Hm, p_model)
    q = geo.project(geo.frame_scale((128, 128), tgt_wh), q_model)
    np.testing.assert_allclose(geo.project(Hi, p), q, atol=1e-9)
    np.testing.assert_allclose(geo.image_to_model_H(Hi, src_wh, tgt_wh), Hm, atol=1e-10)


def test_corner_error_hand_cases():
    I = np.eye(3)
    assert geo.corner_error(I, I, 128, 128) == pytest.approx(0.0)
    T = np.array([[1, 0, 3], [0, 1, 4], [0, 0, 1]], float)  # a 3-4-5 translation
    assert geo.corner_error(T, I, 128, 128) == pytest.approx(5.0)
    b = geo.corner_error(np.stack([I, T]), np.stack([I, I]), 128, 128)
    np.testing.assert_allclose(b, [0.0, 5.0])


# ----------------------------------------------------------------------------------------------
# the validity check, against what warping does

SRC_WH = (32, 32)
CANVAS_OFFSET = 84.0  # where the source's top-left lands on the canvases below


def _coverage(H, canvas: int) -> float:
    """How many canvas pixels show the source when it is warped with ``H`` (shifted to the canvas's
    middle), in pixels: OpenCV's inverse mapping, a ones image, bilinear."""
    T = np.array([[1, 0, CANVAS_OFFSET], [0, 1, CANVAS_OFFSET], [0, 0, 1]])
    ones = np.ones(SRC_WH[::-1], np.float32)
    return float(cv2.warpPerspective(ones, T @ H, (canvas, canvas), flags=cv2.INTER_LINEAR).sum())


def _quad_area(H) -> float:
    """The shoelace area of the source's extent ``[-0.5, w - 0.5] x [-0.5, h - 0.5]`` under ``H``."""
    w, h = SRC_WH
    q = geo.project(H, np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]))
    x, y = q[:, 0], q[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_proper_homography_warps_onto_its_corner_quadrilateral():
    rng = np.random.default_rng(3)
    for disp in random_disp(rng, 20, rho=10.0):
        H = geo.disp_to_H(disp, SRC_WH[1], SRC_WH[0])
        assert geo.homography_defect(H, SRC_WH) is None and geo.is_proper(-H, SRC_WH)
        small, large = _coverage(H, 200), _coverage(H, 400)
        assert small == pytest.approx(large, abs=1e-3)  # bounded: all of it on the smaller canvas
        assert small == pytest.approx(_quad_area(H), rel=0.03)


def test_horizon_inside_the_source_is_refused_and_unbounded_when_warped():
    H = np.array([[1, 0, 0], [0, 1, 0], [-0.05, 0, 1.0]])  # w = 0 at x = 20, inside the 32 px source
    assert geo.homography_defect(H, SRC_WH) == "horizon"
    assert geo.homography_defect(H, (16, 32)) is None  # a source narrower than 20 px stays in front
    # The part beyond the horizon is drawn on the far side and reaches to infinity.
    assert _coverage(H, 400) > _coverage(H, 200) + 100


def test_mirror_is_refused_and_warps_mirrored():
    w, h = SRC_WH
    H = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]])
    assert geo.homography_defect(H, SRC_WH) == "flip"
    img = np.zeros((h, w), np.float32)
    img[:, : w // 2] = 1.0
    out = cv2.warpPerspective(img, H, SRC_WH)
    assert out[:, : w // 2].max() == 0 and out[:, w // 2 :].min() == 1  # the left half shows on the right


def test_collapse_and_what_any_warp_needs():
    tiny = np.diag([1e-3, 1e-3, 1.0])
    assert geo.homography_defect(tiny, SRC_WH) == "collapse"
    assert geo.homography_defect(tiny) is None  # a warp can still use it
    assert _coverage(tiny, 200) < 1e-4 * SRC_WH[0] * SRC_WH[1] * 10
    assert geo.homography_defect(np.eye(3)[:2]) == "shape"
    assert geo.homography_defect(np.full((3, 3), np.nan), SRC_WH) == "non-finite"
    assert geo.homography_defect([[1, 2, 3], [2, 4, 6], [0, 0, 1]]) == "singular"
    assert geo.homography_defect(np.array([[1, 0, 1], [0, 1, 0], [0.01, 0, 0]]), SRC_WH) == "horizon"  # w = 0 at TL
    assert set(geo.DEFECTS) == {"shape", "non-finite", "singular", "horizon", "flip", "collapse"}


def test_project_many_is_perspectiveTransform_and_project_also_on_the_horizon():
    rng = np.random.default_rng(0)
    H = geo.disp_to_H(random_disp(rng, 1)[0], 240, 320)
    pts = rng.uniform(-50, 400, (5000, 2))
    got = geo.project_many(H, pts)
    np.testing.assert_allclose(got, cv2.perspectiveTransform(pts[None], H)[0], rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(got, geo.project(H, pts), rtol=1e-13, atol=1e-12)
    # A homography whose horizon (w = 0) is the line x = 100: OpenCV's (0, 0) there is not an answer.
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-0.01, 0.0, 1.0]])
    on = np.array([[100.0, 5.0], [100.0, -7.0], [3.0, 4.0]])
    with np.errstate(all="ignore"):
        expected = geo.project(tilt, on)
    got = geo.project_many(tilt, on)
    assert not np.isfinite(got[:2]).all() and np.array_equal(np.isfinite(got), np.isfinite(expected))
    np.testing.assert_allclose(got[2], expected[2], rtol=1e-13)
    assert geo.project_many(np.eye(3), np.zeros((1, 2))).tolist() == [[0.0, 0.0]]  # a true (0, 0) stays


def test_weighted_dlt_is_findHomography_on_exact_points_and_weights_pick_the_inliers():
    rng = np.random.default_rng(3)
    H = geo.disp_to_H(random_disp(rng, 1)[0], 240, 320)
    src = rng.uniform(0, 320, (40, 2))
    dst = cv2.perspectiveTransform(src[None], H)[0]
    ref, _ = cv2.findHomography(src, dst, 0)
    got = geo.weighted_dlt(src, dst, np.ones(len(src)))
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(got, H, rtol=1e-7, atol=1e-9)
    assert got[2, 2] == 1.0
    # Ten pairs moved far off: with weight 0 they do not count; with weight 1 they pull the answer off.
    bad = dst.copy()
    bad[:10] += rng.uniform(20, 40, (10, 2))
    w = np.r_[np.zeros(10), np.ones(30)]
    np.testing.assert_allclose(geo.weighted_dlt(src, bad, w), H, rtol=1e-7, atol=1e-9)
    assert geo.corner_error(geo.weighted_dlt(src, bad, np.ones(40)), H, 240, 320) > 1.0


def test_corner_shift_is_the_largest_corner_distance():
    rng = np.random.default_rng(4)
    a, b = (geo.disp_to_H(d, 240, 320) for d in random_disp(rng, 2))
    c = geo.image_corners(240, 320)
    expected = np.linalg.norm(cv2.perspectiveTransform(c[None], a)[0] - cv2.perspectiveTransform(c[None], b)[0],
                              axis=1).max()
    assert geo.corner_shift(a, b, (320, 240)) == pytest.approx(expected, rel=1e-12)
    assert geo.corner_shift(a, a, (320, 240)) == 0.0
    shift = np.array([[1.0, 0, 3.0], [0, 1, -4.0], [0, 0, 1]])
    assert geo.corner_shift(geo.compose(shift, a), a, (320, 240)) == pytest.approx(5.0)


def test_overlap_shift_measures_the_part_both_images_show():
    shift = np.array([[1.0, 0, 3.0], [0, 1, -4.0], [0, 0, 1]])
    assert geo.overlap_shift(shift, np.eye(3), (320, 240), (320, 240)) == pytest.approx(5.0)
    # A source zoomed 4x about the target's centre: its corners land far outside the target.
    to_c = np.array([[1.0, 0, -159.5], [0, 1, -119.5], [0, 0, 1]])
    from_c = np.linalg.inv(to_c)
    zoom = from_c @ np.diag([4.0, 4.0, 1.0]) @ to_c
    c, s = np.cos(0.01), np.sin(0.01)
    turned = zoom @ from_c @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ to_c  # about the centre
    g = np.stack(np.meshgrid(np.linspace(0, 319, 16), np.linspace(0, 239, 16)), -1).reshape(-1, 2)
    a, b = cv2.perspectiveTransform(g[None], zoom)[0], cv2.perspectiveTransform(g[None], turned)[0]
    inside = (a[:, 0] >= -0.5) & (a[:, 0] <= 319.5) & (a[:, 1] >= -0.5) & (a[:, 1] <= 239.5)
    expected = np.linalg.norm(a[inside] - b[inside], axis=1).max()
    assert geo.overlap_shift(zoom, turned, (320, 240), (320, 240)) == pytest.approx(expected, rel=1e-9)
    assert expected < 0.3 * geo.corner_shift(zoom, turned, (320, 240))
    # No overlap: the corners.
    away = np.array([[1.0, 0, 1000.0], [0, 1, 0], [0, 0, 1]])
    assert geo.overlap_shift(away, np.eye(3), (320, 240), (320, 240)) == pytest.approx(1000.0)
