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
