"""Large images aligned on copies of several long sides: the corner error at full size, and the time.

    OPENBLAS_NUM_THREADS=1 python scripts/measure_working_size.py [--val DIR] [--pairs 16] [--upscale 4]
        [--sides 1024,2048,4096] [--model ihn-1s] [--mosaic]

Pairs: ``ihn compare --protocol fullres`` (:func:`ihn_cli.evaluate.fullres_pair_set`, seed 1234)
from the photos enlarged ``--upscale`` times (interpolated: no detail finer than the photo's); or,
with ``--mosaic``, from mosaics of 3x2 of the photos with a long side of 1024 px (3072x1536, every
pixel a photo's own; :func:`ihn_cli.evaluate.fullres_protocol.make_fullres_pair`, seed 7); or, with
``--example F``, the one pair of ``examples/`` enlarged F times (bicubic: very soft pixels), its
truth ``examples/coffee_gt.json`` scaled alike. Each pair is shrunk (area averaging, as ``ihn align``
reads a large image) to each long side, aligned with the default pipeline, and its answer
converted back to the full pair's pixels; a side at or above the pair's own size aligns the pair
itself. The time is the library's ``align`` alone (no reading).
"""

from __future__ import annotations

import argparse
import platform
import time

import cv2
import numpy as np

from ihn_cli import evaluate as E
from ihn_cli import geometry as geo
from ihn_cli.api import Aligner
from ihn_cli.imageio import image_size, reduce_image


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--val", default="../shared/photos/val")
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--upscale", type=float, default=4.0)
    ap.add_argument("--sides", default="1024,2048,4096")
    ap.add_argument("--model", default="ihn-1s")
    ap.add_argument("--mosaic", action="store_true", help="pairs cut from mosaics of the 1024 px photos")
    ap.add_argument("--example", type=float, default=None, metavar="F", help="the example pair enlarged F times")
    a = ap.parse_args()
    sides = [int(s) for s in a.sides.split(",")]
    if a.example:
        pairs = example_pair(a.example)
    elif a.mosaic:
        pairs = mosaic_pairs(a.val, a.pairs)
    else:
        pairs = E.fullres_pair_set(a.val, a.pairs, 1234, upscale=a.upscale)
    aligner = Aligner.from_pretrained(a.model)
    print(f"{platform.processor() or platform.machine()}; {a.model}, engine {aligner.engine.name}; "
          f"{len(pairs)} pairs, " + (f"the example x{a.example}" if a.example else "mosaics" if a.mosaic
                                     else f"upscale {a.upscale}"))
    errors = {s: [] for s in sides}
    times = {s: [] for s in sides}
    for i, (src, tgt, H_gt) in enumerate(zip(pairs.src, pairs.tgt, pairs.H_gt)):
        line = []
        for side in sides:
            s_w, t_w = reduce_image(src, side), reduce_image(tgt, side)
            t0 = time.perf_counter()
            res = aligner.align(s_w, t_w)
            times[side].append(time.perf_counter() - t0)
            H = geo.resize_H(res.tgt_H_src, image_size(s_w), image_size(src), image_size(t_w), image_size(tgt))
            errors[side].append(float(E.corner_errors(H[None], H_gt[None], image_size(src))[0]))
            line.append(f"{side}: {errors[side][-1]:.3f} px {times[side][-1] * 1000:.0f} ms")
        print(i, "x".join(map(str, image_size(src))), "  ".join(line), flush=True)
    print("\n| long side | MACE (px) | median | < 1 px | ms / pair (median) |\n| ---: | ---: | ---: | ---: | ---: |")
    for side in sides:
        e, t = np.array(errors[side]), np.array(times[side])
        print(f"| {side} | {e.mean():.4f} | {np.median(e):.4f} | {100 * (e < 1).mean():.1f} % | {1000 * np.median(t):.0f} |")


def example_pair(factor: float) -> E.PairSet:
    """The pair of ``examples/`` enlarged ``factor`` times (bicubic), with its truth scaled alike."""
    import json
    from pathlib import Path

    from ihn_cli.imageio import read_image

    root = Path(__file__).resolve().parent.parent / "examples"
    src, tgt = read_image(root / "coffee_src.jpg"), read_image(root / "coffee_tgt.jpg")
    gt = json.loads((root / "coffee_gt.json").read_text())
    big = [cv2.resize(im, (round(im.shape[1] * factor), round(im.shape[0] * factor)), interpolation=cv2.INTER_CUBIC)
           for im in (src, tgt)]
    H = geo.resize_H(np.array(gt["homography"]), image_size(src), image_size(big[0]), image_size(tgt),
                     image_size(big[1]))
    return E.PairSet([big[0]], [big[1]], H[None], ["example"], {"protocol": "example", "factor": factor})


def mosaic_pairs(folder: str, n: int) -> E.PairSet:
    """``n`` fullres-protocol pairs, each from a 3x2 mosaic of six of the photos with a long side of
    1024 px (each resized to 1024x768), with a seventh photo as the donor of the pasted objects."""
    from ihn_cli import data
    from ihn_cli.evaluate.fullres_protocol import make_fullres_pair

    photos = [data._read_rgb(p) for p in data.list_images(folder)]
    big = [p for p in photos if max(p.shape[:2]) >= 1024]
    if len(big) < 7:
        raise SystemExit(f"--mosaic needs 7 photos with a long side of 1024 px or more in {folder}")
    rng = np.random.default_rng(7)
    src, tgt, H_gt = [], [], []
    for _ in range(n):
        idx = rng.permutation(len(big))
        tiles = [cv2.resize(big[i], (1024, 768), interpolation=cv2.INTER_AREA) for i in idx[:6]]
        mosaic = np.concatenate([np.concatenate(tiles[r * 3:(r + 1) * 3], axis=1) for r in range(2)], axis=0)
        s, t, H = make_fullres_pair(mosaic, big[idx[6]], rng)
        src.append(s), tgt.append(t), H_gt.append(H)
    return E.PairSet(src, tgt, np.stack(H_gt), [f"mosaic {k}" for k in range(n)], {"protocol": "mosaic"})


if __name__ == "__main__":
    main()
