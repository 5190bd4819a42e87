"""Frames of a simulated camera over one real photo, with their true homographies.

    python scripts/make_sequence.py PHOTO OUT_DIR [--camera handheld|fixed|slow] [--frames N]
                                    [--size WxH] [--seed S] [--objects N] [--jpeg Q] [--noise SIGMA]
                                    [--flicker F] [--objects-from DIR]

Cameras:

* ``handheld`` (default): the photo seen through a smoothly drifting, rotating, zooming window (a
  random walk of the four corners, up to ~6 px per frame at 640x480); PNG frames, no objects.
* ``fixed``: every frame shows the same view (the photo's centre at the frame's aspect ratio, resized
  to the frame size): every true homography is the identity.
* ``slow``: a slowly panning, zooming and rolling view (about 1.5 px per frame at the corners)
  with a little shake (0.2 px).

``fixed`` and ``slow`` look like video: people-sized patches (``--objects`` of them at a time,
default 3, 30-55 % of the frame's height, cut from the other photos of ``--objects-from``, by
default PHOTO's folder) walk through the scene at 2-6 px per frame, entering and leaving it; each
frame gets a lighting flicker (gain 1 + N(0, ``--flicker``), default 0.02), sensor noise
(``--noise``, default 2 grey levels) and JPEG compression (``--jpeg``, default quality 75). The
objects are pasted into the scene, not the frame: they move with the scene as the camera moves.

OUT_DIR gets NNNNNN.png (NNNNNN.jpg with ``--jpeg``) and truth.json:
``{"prev_H_frame": [...], "ref_H_frame": [...], "size": [w, h], "camera": ...}``, 3x3 per frame in
frame pixels: ``prev_H_frame[k]`` maps frame k's pixels to frame k-1's (null for the first),
``ref_H_frame[k]`` maps them to frame 0's (the identity for the first).
"""
import argparse
import json
from pathlib import Path

import cv2
import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("photo")
ap.add_argument("out")
ap.add_argument("--camera", choices=("handheld", "fixed", "slow"), default="handheld")
ap.add_argument("--frames", type=int, default=None, help="default 60 (handheld), 51 (fixed, slow)")
ap.add_argument("--size", default=None, help="default 640x480 (handheld), 768x576 (fixed, slow)")
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--objects", type=int, default=None, help="objects in the scene at a time (default 0 / 3)")
ap.add_argument("--jpeg", type=int, default=None, help="JPEG quality (default none / 75)")
ap.add_argument("--noise", type=float, default=None, help="sensor noise sigma, grey levels (default 0 / 2)")
ap.add_argument("--flicker", type=float, default=None, help="lighting gain sigma (default 0 / 0.02)")
ap.add_argument("--objects-from", default=None, help="folder of photos to cut objects from (default PHOTO's)")
a = ap.parse_args()
video = a.camera != "handheld"
frames = a.frames if a.frames is not None else (51 if video else 60)
size = a.size if a.size is not None else ("768x576" if video else "640x480")
n_objects = a.objects if a.objects is not None else (3 if video else 0)
jpeg = a.jpeg if a.jpeg is not None else (75 if video else None)
noise = a.noise if a.noise is not None else (2.0 if video else 0.0)
flicker = a.flicker if a.flicker is not None else (0.02 if video else 0.0)
w, h = (int(v) for v in size.split("x"))
rng = np.random.default_rng(a.seed)
frame_c = np.float64([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])


# ----------------------------------------------------------------------------------------------
# the scene and the camera: img_H_frame maps a frame pixel to a scene pixel


def scene_and_windows():
    """The scene image (BGR uint8) and ``img_H_frame`` for every frame."""
    img = cv2.imread(a.photo)
    if img is None:
        raise SystemExit(f"cannot read {a.photo}")
    if a.camera == "fixed":  # the photo's centre, cropped to the frame's aspect ratio
        ih, iw = img.shape[:2]
        cw, ch = min(iw, round(ih * w / h)), min(ih, round(iw * h / w))
        img = img[(ih - ch) // 2:(ih - ch) // 2 + ch, (iw - cw) // 2:(iw - cw) // 2 + cw]
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if cw >= w else cv2.INTER_CUBIC)
        return img, [np.eye(3)] * frames
    img = cv2.resize(img, (int(w * 1.6), int(h * 1.6)), interpolation=cv2.INTER_AREA)
    quad = frame_c + np.float64([0.3 * w, 0.3 * h])  # the window's corners in the scene
    out = []
    if a.camera == "handheld":
        vel = np.zeros((4, 2))
        for _ in range(frames):
            vel = 0.8 * vel + rng.normal(0, 1.2, (4, 2)) + rng.normal(0, 1.0, (1, 2))  # shared drift + shake
            quad = np.clip(quad + vel, 0, [img.shape[1] - 1, img.shape[0] - 1])
            out.append(cv2.getPerspectiveTransform(frame_c.astype(np.float32), quad.astype(np.float32)))
        return img, out
    # slow: a steady pan, zoom and roll about the window's centre, plus a little shake.
    pan = rng.normal(0, 1, 2)
    pan *= 1.2 / np.linalg.norm(pan)  # px per frame
    zoom, roll = rng.choice([-1, 1]) * 4e-4, rng.choice([-1, 1]) * 2e-4  # per frame
    centre = quad.mean(axis=0)
    for k in range(frames):
        c, s = np.cos(roll * k), np.sin(roll * k)
        R = np.array([[c, -s], [s, c]]) * (1 + zoom * k)
        q = (quad - centre) @ R.T + centre + pan * k + rng.normal(0, 0.2, (4, 2))
        q = np.clip(q, 0, [img.shape[1] - 1, img.shape[0] - 1])
        out.append(cv2.getPerspectiveTransform(frame_c.astype(np.float32), q.astype(np.float32)))
    return img, out


# ----------------------------------------------------------------------------------------------
# moving objects, in scene pixels


def object_photos() -> list:
    folder = Path(a.objects_from) if a.objects_from else Path(a.photo).parent
    me = Path(a.photo).resolve()
    exts = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in exts and p.resolve() != me)
    if not files:
        raise SystemExit(f"no photos to cut objects from in {folder}")
    return files


class Walker:
    """A people-sized patch of another photo, walking across the scene in a straight line."""

    def __init__(self, files, scene_wh, start_frame):
        sw, sh = scene_wh
        photo = cv2.imread(str(files[rng.integers(len(files))]))
        ph = int(rng.uniform(0.30, 0.55) * h)
        pw = max(8, int(ph * rng.uniform(0.3, 0.45)))
        y0, x0 = rng.integers(0, max(1, photo.shape[0] - ph)), rng.integers(0, max(1, photo.shape[1] - pw))
        patch = photo[y0:y0 + ph, x0:x0 + pw]
        self.patch = cv2.resize(patch, (pw, ph)) if patch.shape[:2] != (ph, pw) else patch
        alpha = np.zeros((ph, pw), np.float32)  # a rounded silhouette with a soft edge
        cv2.ellipse(alpha, (pw // 2, ph // 2), (pw // 2 - 1, ph // 2 - 1), 0, 0, 360, 1.0, -1)
        self.alpha = cv2.GaussianBlur(alpha, (0, 0), 1.5)[..., None]
        speed = rng.uniform(2, 6)
        left = rng.random() < 0.5
        self.x = -pw if left else sw
        self.y = rng.uniform(0.2 * sh, sh - ph - 1)
        self.vx = speed if left else -speed
        self.vy = rng.normal(0, 0.3)
        self.start = start_frame
        self.scene_wh = scene_wh

    def at(self, k):
        return self.x + self.vx * (k - self.start), self.y + self.vy * (k - self.start)

    def gone(self, k):
        x, _ = self.at(k)
        return x < -self.patch.shape[1] - 1 or x > self.scene_wh[0] + 1

    def paste(self, img: np.ndarray, k: int) -> None:
        x, y = self.at(k)
        ph, pw = self.patch.shape[:2]
        # Sub-pixel position: the patch warped by a translation, blended with its alpha.
        M = np.float64([[1, 0, x], [0, 1, y]])
        size = (img.shape[1], img.shape[0])
        p = cv2.warpAffine(self.patch, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        m = cv2.warpAffine(self.alpha, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[..., None]
        img[:] = np.round(img * (1 - m) + p * m).astype(np.uint8)


def main():
    scene, windows = scene_and_windows()
    scene_wh = (scene.shape[1], scene.shape[0])
    files = object_photos() if n_objects > 0 else []
    walkers = []
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    prev_H, ref_H = [], []
    for k in range(frames):
        walkers = [o for o in walkers if not o.gone(k)]
        while len(walkers) < n_objects:
            o = Walker(files, scene_wh, k)
            if k == 0:  # the first objects start anywhere along their path
                o.start -= int(rng.uniform(0, scene_wh[0] / abs(o.vx)))
            walkers.append(o)
        world = scene.copy()
        for o in walkers:
            o.paste(world, k)
        img_H_frame = windows[k]
        frame = cv2.warpPerspective(world, img_H_frame, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        if video:
            f = frame.astype(np.float32) * (1.0 + rng.normal(0, flicker)) + rng.normal(0, noise, frame.shape)
            frame = np.clip(np.round(f), 0, 255).astype(np.uint8)
        if jpeg is not None:
            cv2.imwrite(str(out / f"{k:06d}.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg)])
        else:
            cv2.imwrite(str(out / f"{k:06d}.png"), frame)
        prev_H.append(None if k == 0 else (np.linalg.inv(windows[k - 1]) @ img_H_frame).tolist())
        ref_H.append((np.linalg.inv(windows[0]) @ img_H_frame).tolist())
    truth = {"prev_H_frame": prev_H, "ref_H_frame": ref_H, "size": [w, h], "camera": a.camera,
             "objects": n_objects, "jpeg": jpeg, "noise": noise, "flicker": flicker, "seed": a.seed,
             "photo": Path(a.photo).name}
    (out / "truth.json").write_text(json.dumps(truth))
    print(f"{frames} frames {w}x{h} ({a.camera} camera, {n_objects} objects) in {out}")


main()
