"""Measure full-resolution refinement options on the ``fullres`` pairs, next to SIFT+RANSAC and SIFT+MAGSAC++.

    OMP_NUM_THREADS=2 python scripts/measure_fullres.py [--val DIR] [--pairs N] [--upscale F] [--model NAME]

The network (``--passes``, default 2) runs once per pair; every option then starts from its answer:

* ``network``: no refinement;
* ``ecc``: OpenCV's ECC as ``--refine ecc`` (working size capped at 1024 px);
* ``ecc-full``: ECC at the images' own size (cap 4096 px);
* ``fullres``: :func:`ihn_cli.fullres.refine_fullres` from the network's answer;
* ``fullres+restart``: :func:`ihn_cli.fullres.refine_or_restart` (``--refine fullres``'s retries
  from other starts where the first answer is doubtful, without their network passes);
* ``ecc+fullres``: the full-resolution stage from ECC's answer.

Scores are corner errors in the target's own pixels; the time is the option's own (after the network).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from ihn_cli import data
from ihn_cli import evaluate as E
from ihn_cli import fullres as FR
from ihn_cli import refine as rf
from ihn_cli.api import Aligner
from ihn_cli.evaluate.fullres_protocol import fullres_pairs
from ihn_cli.fullres import refine_or_restart
from ihn_cli.photometric import gray_float


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--val", default="/work/shared/photos/val")
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--upscale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default="ihn-1s")
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--cache", default=None, help="An .npz of the network's answers, read when it exists, else written "
                    "(the network's time is then not measured).")
    ap.add_argument("--skip", default="", help="Comma-separated options not to run.")
    ap.add_argument("--verbose", action="store_true", help="Also each pair's errors.")
    a = ap.parse_args()
    photos = [data._read_rgb(p) for p in data.list_images(a.val)]
    src, tgt, H_gt, _ = fullres_pairs(photos, a.pairs, a.seed, upscale=a.upscale)
    aligner = Aligner.from_pretrained(a.model, device="cpu")
    px = np.array([s.shape[0] * s.shape[1] for s in src], np.float64)
    options = {
        "ecc": lambda s, t, H: rf.refine_ecc(s, t, H).tgt_H_src,
        "ecc-full": lambda s, t, H: rf.refine_ecc(s, t, H, max_side=4096).tgt_H_src,
        "fullres": lambda s, t, H: FR.refine_fullres(s, t, H).tgt_H_src,
        "fullres+restart": lambda s, t, H: refine_or_restart(s, t, H).tgt_H_src,
        "ecc+fullres": lambda s, t, H: FR.refine_fullres(s, t, rf.refine_ecc(s, t, H).tgt_H_src).tgt_H_src,
    }
    options = {k: v for k, v in options.items() if k not in a.skip.split(",")}
    est = {k: [] for k in ("network", *options, "SIFT+RANSAC", "SIFT+MAGSAC++")}
    secs = {k: 0.0 for k in est}
    cache = {}
    if a.cache and os.path.exists(a.cache):
        cache = dict(np.load(a.cache))
    for i in range(len(src)):
        t0 = time.perf_counter()
        H_net = (cache[str(i)] if str(i) in cache else
                 aligner.align(src[i], tgt[i], passes=a.passes, refine="none", confidence="none").tgt_H_src)
        secs["network"] += time.perf_counter() - t0
        cache[str(i)] = H_net
        est["network"].append(H_net)
        s_gray, t_gray = (gray_float(x)[0] for x in (src[i], tgt[i]))
        for k, fn in options.items():
            t0 = time.perf_counter()
            est[k].append(fn(s_gray, t_gray, H_net))
            secs[k] += time.perf_counter() - t0
        for k, fn in (("SIFT+RANSAC", E.sift_ransac), ("SIFT+MAGSAC++", E.sift_magsac)):
            t0 = time.perf_counter()
            H = fn(src[i], tgt[i])
            secs[k] += time.perf_counter() - t0
            est[k].append(np.eye(3) if H is None else H)
    if a.cache:
        np.savez(a.cache, **cache)
    wh = [(s.shape[1], s.shape[0]) for s in src]
    print(f"{len(src)} fullres pairs from {a.val}, upscale {a.upscale:g}, seed {a.seed}; "
          f"sizes {min(wh)}..{max(wh)}; model {a.model}, {a.passes} passes; "
          f"CPU {platform.processor() or platform.machine()}")
    print(f"{'method':<16}{'MACE':>8}{'median':>8}{'p90':>8}{'<1px':>7}{'<3px':>7}{'s/Mpx':>8}")
    errs = {k: E.corner_errors(np.stack(Hs), H_gt, wh) for k, Hs in est.items()}
    if a.verbose:
        print("pair  " + "".join(f"{k:>14}" for k in errs))
        for i in range(len(src)):
            print(f"{i:4d}  " + "".join(f"{errs[k][i]:14.3f}" for k in errs))
    for k, e in errs.items():
        print(f"{k:<16}{e.mean():8.3f}{np.median(e):8.3f}{np.percentile(e, 90):8.3f}{int((e < 1).sum()):7d}"
              f"{int((e < 3).sum()):7d}{secs[k] / px.sum() * 1e6:8.3f}")


if __name__ == "__main__":
    main()
