"""Frames of a simulated hand-held camera over one real photo, with their true frame-to-frame homographies.

    python scripts/make_sequence.py PHOTO OUT_DIR [--frames 60] [--size 640x480] [--seed 0]

Each frame is the photo seen through a smoothly drifting, rotating, zooming window (a random
walk of the four corners, up to ~6 px per frame at 640x480). OUT_DIR gets NNNNNN.png and
truth.json: {"prev_H_frame": [3x3 per frame, null for the first]} in frame pixels.
"""
import argparse
import json
from pathlib import Path

import cv2
import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("photo")
ap.add_argument("out")
ap.add_argument("--frames", type=int, default=60)
ap.add_argument("--size", default="640x480")
ap.add_argument("--seed", type=int, default=0)
a = ap.parse_args()
w, h = (int(v) for v in a.size.split("x"))
img = cv2.imread(a.photo)
img = cv2.resize(img, (int(w * 1.6), int(h * 1.6)), interpolation=cv2.INTER_AREA)
rng = np.random.default_rng(a.seed)
frame_c = np.float64([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
quad = frame_c + np.float64([0.3 * w, 0.3 * h])  # the window's corners in the photo
vel = np.zeros((4, 2))
out = Path(a.out)
out.mkdir(parents=True, exist_ok=True)
truth, prev = [], None
for k in range(a.frames):
    vel = 0.8 * vel + rng.normal(0, 1.2, (4, 2)) + rng.normal(0, 1.0, (1, 2))  # shared drift + shake
    quad = np.clip(quad + vel, 0, [img.shape[1] - 1, img.shape[0] - 1])
    img_H_frame = cv2.getPerspectiveTransform(frame_c.astype(np.float32), quad.astype(np.float32))
    frame = cv2.warpPerspective(img, img_H_frame, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    cv2.imwrite(str(out / f"{k:06d}.png"), frame)
    truth.append(None if prev is None else (np.linalg.inv(prev) @ img_H_frame).tolist())
    prev = img_H_frame
(out / "truth.json").write_text(json.dumps({"prev_H_frame": truth}))
print(f"{a.frames} frames {w}x{h} in {out}")
