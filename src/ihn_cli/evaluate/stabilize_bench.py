"""A stabilisation benchmark with truth by construction: a virtual camera over a photo.

Each sequence (:func:`make_shaky`) films a photo through a camera on a smooth path (a slow pan,
a slow turn and zoom) plus hand-shake jitter (each frame shifted and turned by a random amount,
:data:`SHAKE_PX` and :data:`SHAKE_DEG`), with 1-2 objects walking across the scene and JPEG frames.
The truth: ``photo_H_frame`` (smooth path times jitter) and ``photo_H_smooth`` (the smooth path).

Residual jitter (:func:`residual_jitter`): the output frames' corners seen in the smooth truth's
frame (``R_k = inv(photo_H_smooth_k) photo_H_frame_k inv(B_k)`` on the crop's corners), and how far
each frame's corners are from the mean of its two neighbours', RMS over frames and corners, px.
Slow differences between a method's smooth path and the truth's (a lag, a flatter curve) barely
count; shake counts in full. The unstabilised input scores the shake itself.

Methods: ``ihn stabilize``'s path and smoothing (:mod:`ihn_cli.stabilize`) and a vidstab-style
baseline (:func:`vidstab_corrections`: LK tracks, ``estimateAffinePartial2D``, a moving average of
the trajectory), both cropped by the same rule (the largest rectangle valid in every frame); and the
L1-optimal path constrained to the crop the baseline kept (``ihn-l1-at-vidstab-crop``: a centred
crop of at least the baseline's area, which the L1 path keeps valid in every frame).
"""

from __future__ import annotations

import itertools
import os
import tempfile
import time

import cv2
import numpy as np

from .. import geometry as geo

__all__ = ["SHAKE_DEG", "SHAKE_PX", "make_shaky", "residual_jitter", "run_shake_bench", "shaky_frames", "shaky_shot",
           "vidstab_corrections"]

#: Hand-shake: each frame's random shift (std, px of the frame) and turn (std, degrees).
SHAKE_PX = 4.0
SHAKE_DEG = 0.4


def _similarity(angle_deg, scale, tx, ty, centre) -> np.ndarray:
    a = np.radians(angle_deg)
    c, s = scale * np.cos(a), scale * np.sin(a)
    cx, cy = centre
    return np.array([[c, -s, cx - c * cx + s * cy + tx], [s, c, cy - s * cx - c * cy + ty], [0, 0, 1]])


def make_shaky(photo: np.ndarray, rng, *, frames: int = 60, size=(640, 360), fps: float = 30.0,
               walkers: np.ndarray | None = None):
    """A shaky sequence over ``photo`` (``(H, W, 3)`` uint8 RGB, larger than ``size``).

    Returns ``(frames [(h, w, 3) uint8 RGB], photo_H_frame (T, 3, 3), photo_H_smooth (T, 3, 3))``.
    ``walkers``: an image the walking objects are cut from (None: no objects).
    """
    shot = shaky_shot(photo.shape[1::-1], rng, frames=frames, size=size, fps=fps, walkers=walkers)
    return list(shaky_frames(photo, shot)), shot["truth"], shot["smooth"]


def shaky_shot(photo_wh, rng, *, frames: int = 60, size=(640, 360), fps: float = 30.0,
               walkers: np.ndarray | None = None) -> dict:
    """The camera of a shaky sequence over a photo of ``photo_wh`` (w, h), without its pixels:
    ``{"truth": photo_H_frame (T, 3, 3), "smooth": photo_H_smooth (T, 3, 3), "objects", "size",
    "fps"}``; :func:`shaky_frames` films it (one frame at a time)."""
    W, H = photo_wh
    w, h = size
    T = frames
    t = np.arange(T) / fps
    dur = T / fps
    # the smooth path: the frame's centre pans along a slow curve, slow turn and zoom
    margin = np.array([W - w * 1.1, H - h * 1.1]) / 2
    start = np.array([W / 2, H / 2]) + rng.uniform(-0.5, 0.5, 2) * margin
    vel = rng.uniform(-1, 1, 2) * margin / max(dur, 1e-6) * 0.8
    wob = rng.uniform(-0.15, 0.15, 2) * margin
    period = rng.uniform(4.0, 8.0)
    centre = start[None] + vel[None] * (t[:, None] - dur / 2) + wob[None] * np.sin(2 * np.pi * t / period)[:, None]
    angle = rng.uniform(-2, 2) * np.sin(2 * np.pi * t / (2 * period))
    zoom = 1 + rng.uniform(-0.03, 0.03) * np.sin(2 * np.pi * t / (1.5 * period))
    fc = ((w - 1) / 2, (h - 1) / 2)
    smooth = np.stack([_similarity(a, z, cx - fc[0], cy - fc[1], fc) for a, z, (cx, cy) in zip(angle, zoom, centre)])
    jit = np.stack([_similarity(rng.normal(0, SHAKE_DEG), 1.0, *rng.normal(0, SHAKE_PX, 2), fc) for _ in range(T)])
    truth = np.stack([geo.compose(s, j) for s, j in zip(smooth, jit)])
    objs = []
    if walkers is not None:
        for _ in range(int(rng.integers(1, 3))):
            ow, oh = int(rng.integers(40, 70)), int(rng.integers(80, 130))
            y0, x0 = int(rng.integers(0, walkers.shape[0] - oh)), int(rng.integers(0, walkers.shape[1] - ow))
            patch = walkers[y0:y0 + oh, x0:x0 + ow].copy()
            p0 = centre[0] + rng.uniform(-0.4, 0.4, 2) * np.array([w, h])
            v = rng.uniform(-1, 1, 2) * np.array([40.0, 10.0])  # px of the photo per second
            objs.append((patch, p0, v))
    return {"truth": truth, "smooth": smooth, "objects": objs, "size": tuple(size), "fps": float(fps)}


def shaky_frames(photo: np.ndarray, shot: dict):
    """The frames of ``shot`` (:func:`shaky_shot`) filmed over ``photo``, one at a time:
    ``(h, w, 3)`` uint8 RGB, each through JPEG (quality 90)."""
    H, W = photo.shape[:2]
    for k, M in enumerate(shot["truth"]):
        scene = photo
        if shot["objects"]:
            scene = photo.copy()
            for patch, p0, v in shot["objects"]:
                x, y = (p0 + v * k / shot["fps"]).astype(int)
                ph, pw = patch.shape[:2]
                if 0 <= x and 0 <= y and x + pw <= W and y + ph <= H:
                    scene[y:y + ph, x:x + pw] = patch
        img = cv2.warpPerspective(scene, geo.invert(M), shot["size"], flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
        _, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        yield cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()


def residual_jitter(B: np.ndarray, crop, photo_H_frame: np.ndarray, photo_H_smooth: np.ndarray) -> float:
    """RMS, px, of each output frame's crop corners (in the smooth truth's frame) minus the mean of
    its neighbours'. ``B (T, 3, 3)``: frame k's pixel -> the output's; ``crop`` ``(x, y, w, h)``."""
    x, y, w, h = crop
    corners = np.array([[x, y], [x + w - 1, y], [x + w - 1, y + h - 1], [x, y + h - 1]], np.float64)
    r = np.stack([geo.project(geo.compose(geo.compose(geo.invert(s), f), geo.invert(b)), corners)
                  for b, f, s in zip(B, photo_H_frame, photo_H_smooth)])  # (T, 4, 2)
    d = r[1:-1] - 0.5 * (r[:-2] + r[2:])
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=-1))))


def vidstab_corrections(frames: list, radius: int = 15) -> np.ndarray:
    """The vidstab-style recipe: corners tracked by pyramidal LK from each frame to the next, a
    similarity per link (``estimateAffinePartial2D``, RANSAC), the trajectory of (dx, dy, angle)
    summed up and averaged over ``2 radius + 1`` frames; each frame moved by the difference.
    Returns ``B (T, 3, 3)``: frame k's pixel -> the output's."""
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    steps = [np.zeros(3)]
    for a, b in itertools.pairwise(gray):
        pts = cv2.goodFeaturesToTrack(a, maxCorners=200, qualityLevel=0.01, minDistance=30, blockSize=3)
        step = np.zeros(3)
        if pts is not None and len(pts) >= 3:
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None)
            good = st.reshape(-1) == 1
            if good.sum() >= 3:
                M, _ = cv2.estimateAffinePartial2D(pts[good], nxt[good])
                if M is not None:
                    step = np.array([M[0, 2], M[1, 2], np.arctan2(M[1, 0], M[0, 0])])
        steps.append(step)
    traj = np.cumsum(np.array(steps), axis=0)
    pad = np.pad(traj, ((radius, radius), (0, 0)), mode="edge")
    kernel = np.ones(2 * radius + 1) / (2 * radius + 1)
    smooth = np.stack([np.convolve(pad[:, d], kernel, mode="valid") for d in range(3)], axis=1)
    diff = smooth - traj
    B = np.empty((len(frames), 3, 3))
    for k, (dx, dy, da) in enumerate(diff):
        c, s = np.cos(da), np.sin(da)
        B[k] = [[c, -s, dx], [s, c, dy], [0, 0, 1]]
    return B


def run_shake_bench(aligner, photos: list, n_sequences: int, seed: int, *, frames: int = 60, size=(640, 360),
                    smooth_s: float = 1.0, radius: int = 15, progress=None) -> dict:
    """``n_sequences`` shaky sequences from ``photos`` (paths, large enough for ``size``), each
    stabilised by ``ihn stabilize`` (gaussian and l1 when scipy is here) and the vidstab-style baseline."""
    from ..imageio import read_image, to_uint8_rgb
    from ..stabilize import camera_path, plan
    from ..stabilize.crop import centred, largest_valid

    rng = np.random.default_rng(seed)
    usable = [p for p in photos if min(read_image(p).shape[:2]) >= 1.3 * size[1]
              and max(read_image(p).shape[:2]) >= 1.3 * size[0]]
    order = rng.permutation(len(usable))
    try:
        import scipy  # noqa: F401
        methods = ("gaussian", "l1")
    except ImportError:
        methods = ("gaussian",)
    rows = []
    for s in range(n_sequences):
        p = usable[order[s % len(usable)]]
        other = usable[order[(s + 1) % len(usable)]]
        seq, truth, smooth = make_shaky(to_uint8_rgb(read_image(p)), rng, frames=frames, size=size,
                                        walkers=to_uint8_rgb(read_image(other)))
        row = {"sequence": os.path.basename(p), "frames": frames, "size": list(size),
               "input_jitter_px": residual_jitter(np.broadcast_to(np.eye(3), truth.shape), (0, 0, *size), truth, smooth)}
        with tempfile.TemporaryDirectory(prefix="ihn-shake-") as tmp:
            for k, f in enumerate(seq):
                cv2.imwrite(os.path.join(tmp, f"{k:05d}.png"), f[:, :, ::-1])
            if progress:
                progress(f"sequence {s + 1}/{n_sequences}: camera path")
            t0 = time.perf_counter()
            path = camera_path(aligner, tmp, fps=30.0)
            t_path = time.perf_counter() - t0
        for m in methods:
            t0 = time.perf_counter()
            pl = plan(path, method=m, smooth_s=smooth_s, crop="auto")
            row[f"ihn-{m}"] = {"jitter_px": residual_jitter(pl.B, pl.crop, truth, smooth),
                               "crop_kept": pl.crop.to_dict(size)["area_kept"],
                               "seconds": round(t_path + time.perf_counter() - t0, 2)}
        t0 = time.perf_counter()
        B = vidstab_corrections(seq, radius)
        crop = largest_valid(B, size)
        row["vidstab"] = {"jitter_px": residual_jitter(B, crop, truth, smooth), "crop_kept": crop.to_dict(size)["area_kept"],
                          "seconds": round(time.perf_counter() - t0, 2)}
        if "l1" in methods:  # the L1 path under the crop the baseline kept (or a little larger)
            ratio = float(np.ceil(np.sqrt(row["vidstab"]["crop_kept"]) * 1000) / 1000)
            while centred(size, ratio).to_dict(size)["area_kept"] < row["vidstab"]["crop_kept"] and ratio < 1:
                ratio = min(1.0, ratio + 0.002)
            pl = plan(path, method="l1", crop=ratio)
            row["ihn-l1-at-vidstab-crop"] = {"jitter_px": residual_jitter(pl.B, pl.crop, truth, smooth),
                                             "crop_kept": pl.crop.to_dict(size)["area_kept"], "crop_ratio": ratio,
                                             "invalid_frames": pl.invalid_frames}
        rows.append(row)
    names = [f"ihn-{m}" for m in methods] + ["vidstab"] + (["ihn-l1-at-vidstab-crop"] if "l1" in methods else [])
    summary = {n: {"jitter_px": float(np.mean([r[n]["jitter_px"] for r in rows])),
                   "crop_kept": float(np.mean([r[n]["crop_kept"] for r in rows]))} for n in names}
    summary["input"] = {"jitter_px": float(np.mean([r["input_jitter_px"] for r in rows])), "crop_kept": 1.0}
    return {"seed": seed, "smooth_s": smooth_s, "vidstab_radius": radius, "sequences": rows, "methods": summary}
