"""``ihn stabilize``: smoothing (Gaussian, L1-optimal), the crop, a shaky sequence against its truth,
and the CLI's bad inputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from cli_support import ihn
from test_stitch import scene

from ihn_cli import geometry as geo
from ihn_cli.evaluate.stabilize_bench import (
    make_shaky,
    residual_jitter,
    shaky_frames,
    shaky_shot,
    vidstab_corrections,
)
from ihn_cli.stabilize import CameraPath, plan
from ihn_cli.stabilize import crop as cr
from ihn_cli.stabilize import smooth as sm

try:
    import scipy  # noqa: F401
    HAVE_SCIPY = True
except ImportError:
    HAVE_SCIPY = False


def test_gaussian_keeps_a_steady_pan_to_the_ends_and_removes_shake():
    t = np.arange(80.0)
    line = np.c_[3 * t + 5, -0.5 * t + 2, 0 * t + 7]
    assert np.abs(sm.gaussian(line, 6) - line).max() < 1e-9
    noisy = line + np.random.default_rng(0).normal(0, 2, line.shape)
    err = np.abs(sm.gaussian(noisy, 6) - line)
    assert err.mean() < 0.3 * np.abs(noisy - line).mean()
    assert err[[0, -1]].max() < 3  # the end frames are smoothed too, not pinned to their data
    assert np.array_equal(sm.gaussian(noisy, 0), noisy)


@pytest.mark.skipif(not HAVE_SCIPY, reason="scipy (the stabilize extra) is not installed")
def test_l1_path_stays_within_its_bound_and_is_piecewise_simple():
    rng = np.random.default_rng(1)
    t = np.arange(60.0)
    truth = np.c_[np.where(t < 30, 0.0, 2 * (t - 30)), 0 * t + 4]  # still, then a pan
    noisy = truth + rng.normal(0, 1.5, truth.shape)
    s = sm.l1_optimal(noisy, 5.0)
    assert np.abs(s - noisy).max() <= 5.0 + 1e-6
    d3 = np.abs(np.diff(s, 3, axis=0))
    assert (d3 < 1e-6).mean() > 0.9  # sparse third differences: still, steady or evenly turning segments
    # the shake is gone (the path may lag the truth: it moves only as much as the bound forces it)
    assert np.abs(np.diff(s, 2, axis=0)).sum() < 0.1 * np.abs(np.diff(noisy, 2, axis=0)).sum()


def test_l1_without_scipy_is_a_model_error(monkeypatch):
    import sys

    from ihn_cli.errors import ModelError

    monkeypatch.setitem(sys.modules, "scipy", None)
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)
    with pytest.raises(ModelError, match="needs scipy"):
        sm.l1_optimal(np.zeros((5, 2)), 1.0)


def test_crop_auto_is_the_largest_rectangle_valid_in_every_frame():
    wh = (200, 100)
    shifts = [(0, 0), (6, 0), (-4, 3), (0, -2)]  # frame k moved by (dx, dy) in the output
    B = np.stack([np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]]) for dx, dy in shifts])
    c = cr.largest_valid(B, wh)
    x, y, w, h = c
    # valid: x in [6, 196), y in [3, 98): 190 x 95, the aspect 2:1 caps it at 190 x 95
    assert x >= 6 and x + w <= 196 and y >= 3 and y + h <= 98
    assert w >= 186 and h >= 92 and w % 2 == 0 and h % 2 == 0
    assert cr.invalid_frames(B, wh, c) == 0
    assert cr.invalid_frames(B, wh, cr.Crop(0, 0, 200, 100)) == 3
    assert cr.centred(wh, 0.8) == (20, 10, 160, 80)


def _truth_path(truth):
    """The exact camera path of a synthetic sequence: C_k = inv(F_0) F_k."""
    return np.stack([geo.compose(geo.invert(truth[0]), f) for f in truth])


def test_smoothed_path_of_a_shaky_sequence_follows_the_smooth_truth():
    rng = np.random.default_rng(2)
    frames, truth, smooth = make_shaky(scene(720, 480), rng, frames=48, size=(240, 160))
    path = CameraPath(_truth_path(truth), (240, 160), 30.0)
    base = residual_jitter(np.broadcast_to(np.eye(3), truth.shape), (0, 0, 240, 160), truth, smooth)
    methods = ["gaussian"] + (["l1"] if HAVE_SCIPY else [])
    for method in methods:
        p = plan(path, method=method, smooth_s=0.5, crop="auto")
        assert p.invalid_frames == 0 and p.crop[2] * p.crop[3] > 0.5 * 240 * 160
        assert residual_jitter(p.B, p.crop, truth, smooth) < 0.25 * base
        # the smooth camera S_k against the truth's, both in frame 0's pixels
        c = geo.image_corners(160, 240)
        want = np.stack([geo.project(geo.compose(geo.invert(truth[0]), s), c) for s in smooth])
        got = np.stack([geo.project(s, c) for s in p.S])
        # the Gaussian follows the smooth truth; the L1 path moves only as far as its bound (10 % of
        # each side, 24 px) forces it, so it may keep still where the truth turns slowly
        assert np.abs(got - want).mean() < (4.0 if method == "gaussian" else 24.0), method
    p = plan(path, method="gaussian", crop=0.8)
    assert p.crop == cr.centred((240, 160), 0.8)
    assert np.abs(sm.corner_path(p.S, (240, 160)) - sm.corner_path(path.H, (240, 160))).max() <= 24 + 1e-6


def test_a_shaky_shot_is_filmed_one_frame_at_a_time():
    # a long video for the memory check is written as it is filmed: the same frames as make_shaky's
    photo = scene(720, 480)
    frames, truth, smooth = make_shaky(photo, np.random.default_rng(9), frames=6, size=(240, 160), walkers=photo)
    shot = shaky_shot((720, 480), np.random.default_rng(9), frames=6, size=(240, 160), walkers=photo)
    assert np.array_equal(shot["truth"], truth) and np.array_equal(shot["smooth"], smooth)
    stream = shaky_frames(photo, shot)
    assert np.array_equal(next(stream), frames[0])
    assert all(np.array_equal(a, b) for a, b in zip(stream, frames[1:]))


def test_vidstab_baseline_reduces_the_shake():
    rng = np.random.default_rng(3)
    frames, truth, smooth = make_shaky(scene(720, 480), rng, frames=30, size=(240, 160))
    B = vidstab_corrections(frames, radius=5)
    base = residual_jitter(np.broadcast_to(np.eye(3), truth.shape), (0, 0, 240, 160), truth, smooth)
    assert residual_jitter(B, cr.largest_valid(B, (240, 160)), truth, smooth) < 0.5 * base


def _write_video(path, frames, fps=20.0):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, frames[0].shape[1::-1])
    for f in frames:
        w.write(f[:, :, ::-1])
    w.release()


@pytest.mark.slow
def test_cli_stabilize_writes_a_steadier_video(tmp_path):
    rng = np.random.default_rng(4)
    frames, truth, smooth = make_shaky(scene(720, 480), rng, frames=16, size=(240, 160))
    src, out = tmp_path / "shaky.avi", tmp_path / "steady.mp4"
    _write_video(src, frames)
    r = ihn(["stabilize", str(src), "-o", str(out), "--smooth", "0.4"])
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["frames"] == 16 and d["fps"] == 20.0 and d["crop"]["invalid_frames"] == 0
    cap = cv2.VideoCapture(str(out))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 16
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == tuple(d["output_size"])
    before, after = np.array(d["path"]["before"])[:, :2], np.array(d["path"]["after"])[:, :2]
    shake = lambda p: np.abs(p[1:-1] - 0.5 * (p[:-2] + p[2:])).mean()
    assert shake(after) < 0.3 * shake(before)


def test_cli_bad_inputs(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all" * 10)
    r = ihn(["stabilize", str(bad), "-o", str(tmp_path / "out.mp4")])
    assert (r.exit_code, r.stderr.strip()) == (3, f"Error: cannot open video '{bad}'")
    r = ihn(["stabilize", str(tmp_path / "missing.mp4"), "-o", str(tmp_path / "out.mp4")])
    assert r.exit_code == 3 and "not found" in r.stderr
    one = tmp_path / "one"
    one.mkdir()
    cv2.imwrite(str(one / "0.png"), scene(64, 48))
    r = ihn(["stabilize", str(one), "-o", str(tmp_path / "out.mp4")])
    assert r.exit_code == 3 and "stabilising needs at least two" in r.stderr
    r = ihn(["stabilize", str(one), "-o", str(tmp_path / "out.gif")])
    assert r.exit_code == 4 and "unknown video extension" in r.stderr
    r = ihn(["stabilize", str(one), "-o", str(tmp_path / "out.mp4"), "--crop", "1.5"])
    assert r.exit_code == 2
    assert not (tmp_path / "out.mp4").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["broken.mp4", "one"]
