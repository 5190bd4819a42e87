"""Video stabilisation: the camera path from the frames' links, smoothed, the frames warped by the
correction and cropped to what stays valid.

>>> from ihn_cli import Aligner
>>> from ihn_cli.stabilize import stabilize
>>> record = stabilize(Aligner.from_pretrained("ihn-1s"), "shaky.mp4", "steady.mp4", smooth_s=1.0)

Two passes over the video, so that memory does not grow with its length: the camera path
(:mod:`.path`), then, once it is smoothed (:mod:`.smooth`) and the crop chosen (:mod:`.crop`), the
frames warped and written (:mod:`.video`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import geometry as geo
from . import crop as cr
from . import smooth as sm
from .path import CameraPath, camera_path, video_fps

__all__ = ["L1_BOUND", "CameraPath", "Plan", "camera_path", "describe_path", "plan", "stabilize", "video_fps"]

#: With ``--method l1`` and ``--crop auto`` or ``none``: each corner may move at most this share of
#: the frame's side (the paper's crop window of 80 %).
L1_BOUND = 0.1


@dataclass
class Plan:
    """``S (T, 3, 3)`` the smooth camera path (output pixel -> frame 0's), ``B (T, 3, 3)`` the
    corrections (frame k's pixel -> the output's), the ``crop`` and how many frames leave part of
    it uncovered (``invalid_frames``, 0 with ``crop="auto"``)."""

    S: np.ndarray
    B: np.ndarray
    crop: cr.Crop
    invalid_frames: int


def plan(path: CameraPath, *, method: str = "gaussian", smooth_s: float = 1.0, crop="auto") -> Plan:
    """Smooth ``path`` and choose the crop.

    Args:
        method: ``gaussian`` (sigma ``smooth_s`` seconds) or ``l1`` (:func:`.smooth.l1_optimal`).
        crop: ``"auto"`` (the largest rectangle of the frame's aspect valid in every frame),
            ``"none"`` (the whole frame, black where a frame does not reach) or a ratio in (0, 1]
            (a centred rectangle of that share of each side; the corrections are kept within it).
    """
    if method not in sm.METHODS:
        raise ValueError(f"method must be one of {sm.METHODS}")
    wh = path.wh
    x = sm.corner_path(path.H, wh)
    ratio = crop if isinstance(crop, float) else None
    share = (1 - ratio) / 2 if ratio is not None else L1_BOUND
    bound = np.tile([share * wh[0], share * wh[1]], 4)
    if method == "l1":
        s = sm.l1_optimal(x, bound)
    else:
        s = sm.gaussian(x, smooth_s * path.fps)
        if ratio is not None:
            s = x + np.clip(s - x, -bound, bound)
    S = sm.path_from_corners(s, wh)
    B = sm.corrections(path.H, S)
    if crop == "auto":
        rect = cr.largest_valid(B, wh)
    elif crop == "none":
        rect = cr.Crop(0, 0, wh[0] // 2 * 2, wh[1] // 2 * 2)
    else:
        rect = cr.centred(wh, float(crop))
    return Plan(S, B, rect, cr.invalid_frames(B, wh, rect))


def describe_path(H: np.ndarray, wh) -> list[list[float]]:
    """Per frame ``[x, y, angle_deg, scale]``: where ``H`` puts the frame's centre, the turn and the
    scale of its horizontal axis there (a compact view of a camera path, frame 0's pixels)."""
    w, h = wh
    c = np.array([[(w - 1) / 2, (h - 1) / 2], [(w - 1) / 2 + 1, (h - 1) / 2]])
    out = []
    for M in H:
        a, b = geo.project(M, c)
        d = b - a
        out.append([round(float(a[0]), 3), round(float(a[1]), 3),
                    round(float(np.degrees(np.arctan2(d[1], d[0]))), 4), round(float(np.hypot(*d)), 5)])
    return out


def stabilize(aligner, source, output, *, method: str = "gaussian", smooth_s: float = 1.0, crop="auto",
              max_side: int = 640, fps: float | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """Stabilise ``source`` (a video or a folder of frames) into ``output``; the JSON-able record."""
    from ..sequence import read_frames
    from .video import check_video_output, write_video

    t0 = time.perf_counter()
    check_video_output(output)
    path = camera_path(aligner, source, max_side=max_side, fps=fps, progress=progress)
    p = plan(path, method=method, smooth_s=smooth_s, crop=crop)
    n = write_video(read_frames(source), p.B, p.crop, path.fps, output, progress=progress)
    return {
        "output": str(output), "frames": n, "fps": path.fps, "frame_size": list(path.wh),
        "output_size": [p.crop[2], p.crop[3]], "method": method, "smooth_s": smooth_s if method == "gaussian" else None,
        "crop": {"mode": crop if isinstance(crop, str) else "ratio", **p.crop.to_dict(path.wh),
                 "invalid_frames": p.invalid_frames},
        "bad_links": path.bad_links, "mean_link_confidence": float(np.mean(path.confidence[1:])),
        "path": {"columns": ["x", "y", "angle_deg", "scale"], "before": describe_path(path.H, path.wh),
                 "after": describe_path(p.S, path.wh)},
        "elapsed_s": round(time.perf_counter() - t0, 3),
    }
