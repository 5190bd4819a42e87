"""Tests for ihn_cli.render: warping direction and dtypes, overlays, masks, size parsing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ihn_cli.errors import InputError, MatrixError
from ihn_cli.render import (
    OVERLAY_STYLES,
    check_homography,
    parse_size,
    render_mask,
    render_overlay,
    warp_image,
)

RNG = np.random.default_rng(7)

# A mild projective warp: rotation, scale, shift and some perspective.
H_PROJ = np.array(
    [
        [0.95, -0.12, 6.0],
        [0.10, 1.05, -3.0],
        [2e-4, -3e-4, 1.0],
    ]
)


def project(H, p):
    q = H @ np.array([p[0], p[1], 1.0])
    return q[:2] / q[2]


# --------------------------------------------------------------------------------------------
# warp_image


def test_warp_matches_opencv_exactly():
    src = RNG.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    out = warp_image(src, H_PROJ, (60, 45))
    ref = cv2.warpPerspective(src, H_PROJ, (60, 45), flags=cv2.INTER_LINEAR)
    assert out.shape == (45, 60, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, ref)


@pytest.mark.parametrize("p", [(12.0, 9.0), (30.0, 20.0), (41.0, 33.0)])
def test_source_pixel_lands_at_H_p(p):
    src = np.zeros((48, 56), np.float32)
    src[int(p[1]), int(p[0])] = 1.0
    out = warp_image(src, H_PROJ, (64, 56))
    ys, xs = np.nonzero(out)
    wts = out[ys, xs]
    centroid = np.array([(xs * wts).sum(), (ys * wts).sum()]) / wts.sum()
    expected = project(H_PROJ, p)
    assert np.linalg.norm(centroid - expected) < 0.5
    # ... and not at H^-1 p (the other direction is clearly distinguishable here).
    assert np.linalg.norm(centroid - project(np.linalg.inv(H_PROJ), p)) > 3


def test_warp_keeps_layout_and_dtype():
    H = np.array([[1.0, 0, 2], [0, 1, 1], [0, 0, 1]])  # integer shift: exact copy
    gray = RNG.integers(0, 256, (10, 12), dtype=np.uint8)
    g = warp_image(gray, H, (12, 10))
    assert g.shape == (10, 12) and g.dtype == np.uint8
    np.testing.assert_array_equal(g[1:, 2:], gray[:-1, :-2])
    np.testing.assert_array_equal(g[0], 0)

    one = gray[:, :, None]
    assert warp_image(one, H, (12, 10)).shape == (10, 12, 1)

    rgba = RNG.integers(0, 256, (10, 12, 4), dtype=np.uint8)
    r = warp_image(rgba, H, (12, 10))
    assert r.shape == (10, 12, 4)
    np.testing.assert_array_equal(r[1:, 2:], rgba[:-1, :-2])

    a16 = RNG.integers(0, 65536, (10, 12, 3), dtype=np.uint16)
    w16 = warp_image(a16, H, (12, 10))
    assert w16.dtype == np.uint16
    np.testing.assert_array_equal(w16[1:, 2:], a16[:-1, :-2])

    red = np.zeros((6, 6, 3), np.uint8)
    red[..., 0] = 255
    np.testing.assert_array_equal(warp_image(red, np.eye(3), (6, 6)), red)  # RGB order kept


def test_warp_border_value():
    src = np.full((8, 8), 10, np.uint8)
    out = warp_image(src, np.eye(3), (12, 12), border_value=77)
    assert out[11, 11] == 77 and out[3, 3] == 10
    out3 = warp_image(np.zeros((8, 8, 3), np.uint8), np.eye(3), (12, 12), border_value=(1, 2, 3))
    np.testing.assert_array_equal(out3[11, 11], [1, 2, 3])


@pytest.mark.parametrize(
    "H,match",
    [
        (np.zeros((3, 3)), "singular"),
        (np.array([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]]), "singular"),
        (np.array([[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]]), "non-finite"),
        (np.array([[1.0, 0, np.inf], [0, 1, 0], [0, 0, 1]]), "non-finite"),
        (np.eye(3)[:2], "3x3"),
        ("not a matrix", "3x3"),
    ],
)
def test_bad_homography(H, match):
    with pytest.raises(MatrixError, match=match):
        warp_image(np.zeros((4, 4), np.uint8), H, (4, 4))
    with pytest.raises(MatrixError):
        render_overlay(np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.uint8), H)


def test_check_homography_accepts_lists():
    np.testing.assert_array_equal(check_homography(np.eye(3).tolist()), np.eye(3))


def test_warp_bad_size_and_image():
    with pytest.raises(InputError, match="out of range"):
        warp_image(np.zeros((4, 4), np.uint8), np.eye(3), (0, 4))
    with pytest.raises(InputError, match="C <= 4"):
        warp_image(np.zeros((4, 4, 5), np.uint8), np.eye(3), (4, 4))


# --------------------------------------------------------------------------------------------
# render_overlay


def is_outline(px) -> bool:
    r, g, b = (int(v) for v in px)
    return r > 200 and g > 200 and b < 80


def test_overlay_shape_dtype_and_outline_at_corners():
    src = RNG.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    tgt = np.full((70, 80), 30, np.uint8)  # gray target, different size
    H = np.array([[0.9, 0.1, 10.0], [-0.05, 1.0, 12.0], [1e-4, 2e-4, 1.0]])
    for style in OVERLAY_STYLES:
        out = render_overlay(src, tgt, H, style=style)
        assert out.shape == (70, 80, 3) and out.dtype == np.uint8
        corners = [(0, 0), (49, 0), (49, 39), (0, 39)]
        for c in corners:
            x, y = np.round(project(H, c)).astype(int)
            assert is_outline(out[y, x]), (style, c, out[y, x])
        # Far from the quadrilateral there is no outline colour.
        assert not is_outline(out[2, 78]) and not is_outline(out[68, 2])


def test_overlay_blend_values():
    src = np.full((30, 30, 3), 200, np.uint8)
    tgt = np.full((30, 40, 3), 100, np.uint8)
    H = np.array([[0.5, 0, 5.0], [0, 0.5, 5.0], [0, 0, 1]])  # source covers [5, 19.5]^2
    out = render_overlay(src, tgt, H, style="blend", alpha=0.25)
    np.testing.assert_array_equal(out[12, 12], [125, 125, 125])  # inside: 0.75*100 + 0.25*200
    np.testing.assert_array_equal(out[12, 35], [100, 100, 100])  # outside: the target
    assert (render_overlay(src, tgt, H, style="blend", alpha=0.0)[12, 12] == 100).all()
    assert (render_overlay(src, tgt, H, style="blend", alpha=1.0)[12, 12] == 200).all()


def test_overlay_falsecolor_values():
    tgt = np.zeros((30, 30, 3), np.uint8)
    tgt[:, 15:] = 255  # right half white
    src = np.zeros((30, 30, 3), np.uint8)
    src[:, 10:] = 255  # edge 5 px further left: misaligned under the identity
    out = render_overlay(src, tgt, np.eye(3), style="falsecolor")
    np.testing.assert_array_equal(out[10, 12], [0, 255, 0])  # source only: green
    np.testing.assert_array_equal(out[10, 20], [255, 255, 255])  # both: white
    np.testing.assert_array_equal(out[10, 5], [0, 0, 0])  # neither: black
    # Target bright, source dark: magenta.
    out2 = render_overlay(255 - src, 255 - tgt, np.eye(3), style="falsecolor")
    np.testing.assert_array_equal(out2[10, 12], [255, 0, 255])
    # Red and blue always carry the target.
    np.testing.assert_array_equal(out[..., 0][5:25, 5:25], out[..., 2][5:25, 5:25])


def test_overlay_checker_alternates_target_and_source_tiles():
    src = np.full((40, 40, 3), 200, np.uint8)
    tgt = np.full((40, 40, 3), 50, np.uint8)
    out = render_overlay(src, tgt, np.eye(3), style="checker", tile=10)
    np.testing.assert_array_equal(out[15, 5], [200, 200, 200])  # tile (1, 0): the source
    np.testing.assert_array_equal(out[5, 15], [200, 200, 200])  # tile (0, 1): the source
    np.testing.assert_array_equal(out[15, 15], [50, 50, 50])  # tile (1, 1): the target
    np.testing.assert_array_equal(out[25, 5], [50, 50, 50])  # tile (2, 0): the target
    # Outside the warped source every tile is the target.
    H = np.array([[0.5, 0, 0], [0, 0.5, 0], [0, 0, 1]])  # source covers [0, 19.5]^2
    out = render_overlay(src, tgt, H, style="checker", tile=10)
    np.testing.assert_array_equal(out[35, 25], [50, 50, 50])  # tile (3, 2) would be the source


@pytest.mark.parametrize("style", ["falsecolor", "checker"])
def test_overlay_shows_1px_and_10px_misalignment_differently(style):
    """How far the overlay departs from an aligned picture grows with the misalignment.

    falsecolor: the mean |green - red| (the source's gray against the target's); checker: the
    mean |overlay - target| (an aligned source tile reproduces the target). Both measured away
    from the outline.
    """
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.integers(0, 256, (96, 128, 3)).astype(np.float32), (0, 0), 2.0)
    tgt = np.clip((noise - noise.mean()) * 3 + 128, 0, 255).astype(np.uint8)  # texture at all angles
    tgt_H_src = np.array([[0.95, -0.05, 4.0], [0.04, 0.97, 3.0], [1e-4, -2e-4, 1.0]])
    src = warp_image(tgt, np.linalg.inv(tgt_H_src), (128, 96))
    covered = warp_image(np.ones((96, 128), np.float32), tgt_H_src, (128, 96)) > 0.999
    inner = cv2.erode(covered.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)

    def departure(dx):
        H = np.array([[1.0, 0, dx], [0, 1, 0], [0, 0, 1]]) @ tgt_H_src
        out = render_overlay(src, tgt, H, style=style).astype(np.float32)
        d = np.abs(out[..., 1] - out[..., 0]) if style == "falsecolor" else np.abs(out - tgt).mean(axis=2)
        return float(d[inner].mean())

    aligned, off_1px, off_10px = departure(0.0), departure(1.0), departure(10.0)
    assert off_1px > 3 * aligned
    assert off_10px > 3 * off_1px


def test_overlay_bad_options_and_points_behind_camera():
    img = np.zeros((20, 20, 3), np.uint8)
    with pytest.raises(InputError, match="style"):
        render_overlay(img, img, np.eye(3), style="sparkle")
    with pytest.raises(InputError, match="tile"):
        render_overlay(img, img, np.eye(3), style="checker", tile=0)
    with pytest.raises(InputError, match="alpha"):
        render_overlay(img, img, np.eye(3), alpha=1.5)
    # A corner maps behind the camera (w < 0): no outline is drawn, and nothing crashes.
    H = np.array([[1.0, 0, 0], [0, 1, 0], [-0.1, 0, 1]])
    out = render_overlay(img, img, H)
    assert out.shape == (20, 20, 3)
    assert not any(is_outline(px) for px in out.reshape(-1, 3))


def test_outline_thickness_grows_with_size():
    def outline_pixels(n):
        img = np.zeros((n, n, 3), np.uint8)
        H = np.array([[0.5, 0, n / 4], [0, 0.5, n / 4], [0, 0, 1]])
        out = render_overlay(img, img, H)
        return sum(is_outline(px) for px in out[n // 2, : n // 2])  # a horizontal cut through the left edge

    assert 2 <= outline_pixels(100) <= 3
    assert outline_pixels(2000) >= 7


# --------------------------------------------------------------------------------------------
# render_mask and parse_size


def test_render_mask_matches_opencv():
    m = RNG.random((32, 32)).astype(np.float32)
    out = render_mask(m, (128, 96))
    assert out.shape == (96, 128) and out.dtype == np.uint8
    ref = np.round(cv2.resize(m, (128, 96), interpolation=cv2.INTER_LINEAR) * 255).astype(np.uint8)
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(render_mask(m[None, None], (128, 96)), ref)  # (1, 1, h, w)
    const = render_mask(np.ones((4, 4)), (8, 8))
    assert (const == 255).all()
    assert (render_mask(np.full((4, 4), np.nan), (8, 8)) == 0).all()
    with pytest.raises(InputError, match="2-D"):
        render_mask(np.zeros((2, 3, 4)), (8, 8))


def test_parse_size():
    assert parse_size("640x480") == (640, 480)
    assert parse_size(" 64 X 48 ") == (64, 48)
    with pytest.raises(InputError, match=r"^invalid size '64x': expected WxH"):
        parse_size("64x")
    for bad in ["x", "abc", "", "64x48x3", "-5x3", "6.5x3"]:
        with pytest.raises(InputError, match="invalid size"):
            parse_size(bad)
    with pytest.raises(InputError, match="positive"):
        parse_size("0x10")
