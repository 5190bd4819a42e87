"""Network passes (``--passes``) on pairs beyond and within the training range; prints a Markdown table.

    OMP_NUM_THREADS=1 python scripts/measure_passes.py [--weights weights/ihn-1s.onnx] [--per-image 4]

Pairs: ``measure_refine.large_motion_pair`` on the ../shared/photos/val photos (512x384, 128x128
crops, corners moved by up to rho px), seed 1234; every configuration sees the same pairs.
"""
import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import measure_refine as M  # noqa: E402

from ihn_cli import Aligner, geometry as geo  # noqa: E402
from ihn_cli.data import load_folder  # noqa: E402
from ihn_cli.pipeline import NETWORK  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--weights", default="weights/ihn-1s.onnx")
ap.add_argument("--val", default="../shared/photos/val")
ap.add_argument("--per-image", type=int, default=4)
ap.add_argument("--rhos", default="32,48,64,96")
args = ap.parse_args()
torch.set_num_threads(1)
al = Aligner.from_file(args.weights, engine="torch", device="cpu", precision="bf16", pipeline=NETWORK)
images, _ = load_folder(args.val)
base = [cv2.resize(im, (512, 384), interpolation=cv2.INTER_AREA) for im in images]
S = 128
print(f"weights {args.weights}, bf16, {args.per_image} pairs per photo of {args.val}\n")
print("| rho | passes | refine | MACE (px) | median | < 1 px | < 3 px | ms / pair |")
print("| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |")
for rho in [int(r) for r in args.rhos.split(",")]:
    pairs = [M.large_motion_pair(img, np.random.default_rng([1234, 3, i, k, rho, 0]), rho, 0)
             for i, img in enumerate(base) for k in range(args.per_image)]
    for passes in (1, 2, 3):
        for refine in ("none", "ecc"):
            t0 = time.perf_counter()
            e = np.array([geo.corner_error(al.align(s, t, passes=passes, refine=refine).tgt_H_src, H, S, S)
                          for s, t, H in pairs])
            ms = (time.perf_counter() - t0) * 1000 / len(pairs)
            print(f"| {rho} | {passes} | {refine} | {e.mean():.2f} | {np.median(e):.2f} | {np.mean(e < 1) * 100:.1f} % "
                  f"| {np.mean(e < 3) * 100:.1f} % | {ms:.0f} |", flush=True)
