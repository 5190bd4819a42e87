"""Property tests of ``ihn_cli.geometry`` (hypothesis, a bounded number of examples each):
round trips of compose / invert / resize, corner displacement <-> H, and the validity check
against what ``cv2.warpPerspective`` does with the same matrix."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ihn_cli import geometry as geo

# No example database: the tests leave nothing in the clone.
EXAMPLES = settings(max_examples=30, deadline=None, database=None)
SIZES = st.tuples(st.integers(16, 640), st.integers(16, 480))  # (w, h)


def _disp(rho: float):
    """``(4, 2)`` corner displacements within +-rho."""
    return arrays(np.float64, (4, 2), elements=st.floats(-rho, rho, allow_nan=False, width=32))


def _H(disp, wh):
    """A homography that moves the corners of a ``wh`` frame by ``disp`` scaled to its size (rho 32 of 128)."""
    w, h = wh
    return geo.disp_to_H(disp * np.array([w, h]) / 128.0, h, w)


def _close(a, b, tol=1e-6):
    np.testing.assert_allclose(geo.normalize(a), geo.normalize(b), rtol=tol, atol=tol)


@EXAMPLES
@given(d1=_disp(32), d2=_disp(32), d3=_disp(32), wh=SIZES)
def test_compose_and_invert_round_trip(d1, d2, d3, wh):
    a, b, c = _H(d1, wh), _H(d2, wh), _H(d3, wh)
    _close(geo.compose(a, geo.invert(a)), np.eye(3), 1e-8)
    _close(geo.invert(geo.invert(a)), a, 1e-8)
    _close(geo.compose(geo.compose(a, b), c), geo.compose(a, geo.compose(b, c)), 1e-8)
    _close(geo.invert(geo.compose(a, b)), geo.compose(geo.invert(b), geo.invert(a)), 1e-8)
    # Torch answers the same as numpy.
    _close(geo.compose(torch.as_tensor(a), torch.as_tensor(b)).numpy(), geo.compose(a, b), 1e-10)


@EXAMPLES
@given(d=_disp(32), src=SIZES, tgt=SIZES, src_to=SIZES, tgt_to=SIZES)
def test_resize_round_trip_and_points(d, src, tgt, src_to, tgt_to):
    H = _H(d, src) @ np.diag([tgt[0] / src[0], tgt[1] / src[1], 1.0])  # some tgt_H_src between the sizes
    there = geo.resize_H(H, src, src_to, tgt, tgt_to)
    _close(geo.resize_H(there, src_to, src, tgt_to, tgt), H, 1e-7)
    _close(geo.image_to_model_H(geo.model_to_image_H(H, src, tgt), src, tgt), H, 1e-7)
    # A source pixel, moved to the resized source's frame, lands where H's answer lands in the resized target's.
    p = np.array([[0.3 * src[0], 0.6 * src[1]]])
    p_resized = geo.project(geo.frame_scale(src, src_to), p)
    np.testing.assert_allclose(geo.project(there, p_resized),
                               geo.project(geo.frame_scale(tgt, tgt_to), geo.project(H, p)), rtol=1e-7, atol=1e-6)


@EXAMPLES
@given(d=_disp(32), wh=SIZES)
def test_disp_to_H_and_H_to_disp_are_inverse(d, wh):
    w, h = wh
    disp = d * np.array([w, h]) / 128.0
    H = geo.disp_to_H(disp, h, w)
    np.testing.assert_allclose(geo.H_to_disp(H, h, w), disp, atol=1e-6 * max(w, h))
    _close(geo.disp_to_H(geo.H_to_disp(H, h, w), h, w), H, 1e-7)
    # The torch path (the network's closed form) agrees with the numpy DLT.
    Ht = geo.disp_to_H(torch.as_tensor(disp[None]), h, w)[0].numpy()
    _close(Ht, H, 1e-7)
    np.testing.assert_allclose(geo.H_to_disp(torch.as_tensor(H[None]), h, w)[0].numpy(), disp,
                               atol=1e-6 * max(w, h))


# ----------------------------------------------------------------------------------------------
# the validity check against warping: a 32 x 32 source on canvases of two sizes

SRC = (32, 32)
OFFSET = np.array([[1, 0, 84.0], [0, 1, 84.0], [0, 0, 1]])  # the source's top-left at (84, 84)


def _coverage(H, canvas: int) -> float:
    ones = np.ones(SRC[::-1], np.float32)
    return float(cv2.warpPerspective(ones, OFFSET @ H, (canvas, canvas), flags=cv2.INTER_LINEAR).sum())


def _extent_area(H) -> float:
    w, h = SRC
    q = geo.project(H, np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]))
    x, y = q[:, 0], q[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@EXAMPLES
@given(d=_disp(6), px=st.floats(-0.008, 0.008), py=st.floats(-0.008, 0.008))
def test_usable_homographies_warp_onto_their_corner_quadrilateral(d, px, py):
    # Corners moved by up to 6 of 31 px (the quadrilateral stays convex: no corner can cross the
    # line through its neighbours), then w = 1 + px x + py y in [0.5, 1.5]: always usable, and all
    # of it on the smaller canvas.
    H = geo.compose(np.array([[1, 0, 0], [0, 1, 0], [px, py, 1.0]]), geo.disp_to_H(d, SRC[1], SRC[0]))
    assert geo.homography_defect(H, SRC) is None and geo.is_proper(-2.0 * H, SRC)  # any scale
    small = _coverage(H, 200)
    assert abs(small - _coverage(H, 400)) < 1e-3
    assert abs(small - _extent_area(H)) < 0.03 * _extent_area(H) + 2.0


@EXAMPLES
@given(a=st.floats(-0.2, -0.05), b=st.floats(-0.02, 0.02))
def test_a_horizon_through_the_source_is_refused_and_warps_unbounded(a, b):
    # w = 1 + a x + b y is 0 between x = 5 and 20 px: part of the source lands beyond the horizon,
    # which a warp draws on the far side, out to infinity.
    H = np.array([[1, 0, 0], [0, 1, 0], [a, b, 1.0]])
    assert geo.homography_defect(H, SRC) == "horizon" and not geo.is_proper(H, SRC)
    assert _coverage(H, 400) > _coverage(H, 200) + 50


@EXAMPLES
@given(d=_disp(6))
def test_a_mirrored_homography_is_refused_and_warps_mirrored(d):
    w, h = SRC
    mirror = np.array([[-1.0, 0, w - 1], [0, 1, 0], [0, 0, 1]])
    H = geo.compose(geo.disp_to_H(d, h, w), mirror)
    assert geo.homography_defect(H, SRC) == "flip"
    # The stripe along the source's left edge shows on the right of what the warp covers.
    img = np.zeros((h, w), np.float32)
    img[:, :4] = 1.0
    stripe = cv2.warpPerspective(img, OFFSET @ H, (200, 200), flags=cv2.INTER_LINEAR)
    cover = cv2.warpPerspective(np.ones_like(img), OFFSET @ H, (200, 200), flags=cv2.INTER_LINEAR)
    xs = np.arange(200, dtype=np.float64)[None, :]
    assert (stripe * xs).sum() / stripe.sum() > (cover * xs).sum() / cover.sum()
    # Without the mirror the same stripe shows on the left.
    plain = cv2.warpPerspective(img, OFFSET @ geo.disp_to_H(d, h, w), (200, 200), flags=cv2.INTER_LINEAR)
    assert (plain * xs).sum() / plain.sum() < (cover * xs).sum() / cover.sum()
