"""Measure ECC refinement and the feature-based init; write docs/refine.md.

    OMP_NUM_THREADS=1 python scripts/measure_refine.py [--val DIR] [--weights FILE] [--out docs/refine.md]

Every figure in the output comes from this run. What is measured:

1. ECC from a controlled start (ground truth + a corner error of exactly r px, each corner moved
   r px in a random direction) on 128 x 128 pairs of the paper's protocol
   (``data.eval_pairs`` on the validation photos, seed fixed), on the same protocol with
   photometric changes and moving objects, and on full-size photos with a known synthetic H.
2. The feature-based init on large motion (rho 64, 96, rotations up to 180 degrees), with an
   *oracle* in place of the network unless ``--weights`` is given: the oracle answers the true
   residual plus 1 px of corner noise (128 frame) when the residual is inside the training range
   (every corner coordinate within +-32 px), and the truth clipped to +-32 px otherwise.

The confidence score is calibrated and measured by ``scripts/calibrate_confidence.py``
(docs/confidence.md).
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time

import cv2
import numpy as np
import torch

from ihn_cli import data
from ihn_cli import geometry as geo
from ihn_cli import refine as rf
from ihn_cli.api import Aligner
from ihn_cli.model import PRESETS, build_model
from ihn_cli.pipeline import NETWORK

S = 128
RNG_SEED = 0


# ----------------------------------------------------------------------------------------------
# pairs


def perturbed(H, r: float, w: int, h: int, rng) -> np.ndarray:
    """``H`` with each of the ``w x h`` source's corners moved ``r`` px (target pixels) in a random
    direction: a start whose average corner error is exactly ``r``."""
    c = geo.image_corners(h, w)
    ang = rng.uniform(0, 2 * np.pi, 4)
    return geo.dlt(c, geo.project(H, c) + r * np.c_[np.cos(ang), np.sin(ang)])


def protocol_pairs(images, per_image: int, seed: int, hard: bool):
    """128 x 128 pairs as (src uint8 RGB, tgt, H_gt): the paper's protocol, or (hard) with
    photometric changes and moving objects (``data.PairSource``)."""
    to_u8 = lambda x: np.ascontiguousarray(np.round(x.transpose(1, 2, 0) * 255).astype(np.uint8))  # noqa: E731
    if not hard:
        src, tgt, disp = data.eval_pairs(images, per_image, seed, data.PairOptions())
        return [(to_u8(s), to_u8(t), geo.disp_to_H(d.astype(np.float64), S, S)) for s, t, d in zip(src, tgt, disp)]
    ps = data.PairSource(images, data.PairOptions(photometric=True, moving_objects=True, blur=0.5, noise=0.5))
    out = []
    for k in range(per_image * len(images)):
        s, t, d = ps.pair(seed, k)
        out.append((s, t, geo.disp_to_H(d.astype(np.float64), S, S)))
    return out


def full_size_pairs(folder: str, per_photo: int, seed: int, min_side: int = 1000):
    """Photos whose long side is >= ``min_side`` at their own size: the target is the photo, the
    source the photo warped by a known H (corners moved up to 12.5 % of each side; mirrored border)."""
    out = []
    for k, path in enumerate(data.list_images(folder)):
        img = data._read_rgb(path)
        h, w = img.shape[:2]
        if max(h, w) < min_side:
            continue
        for j in range(per_photo):
            rng = np.random.default_rng([seed, k, j])
            disp = rng.uniform(-1, 1, (4, 2)) * np.array([w, h]) * 0.125
            H = geo.disp_to_H(disp, h, w)  # tgt_H_src, both images w x h
            src = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_REFLECT)
            out.append((src, img, H, os.path.basename(path)))
    return out


def large_motion_pair(img, rng, rho: float, max_rot_deg: float):
    """A 128 x 128 pair from a 512 x 384 image: the target is a crop, the source the crop's
    quadrilateral (corners moved up to ``rho`` px, then rotated by up to ``max_rot_deg`` about the
    centre) warped onto the square (mirrored border). Returns (src, tgt, tgt_H_src)."""
    Hh, Ww = img.shape[:2]
    margin = int(np.ceil(rho + (0.21 * S if max_rot_deg > 0 else 0)))
    x0 = rng.integers(margin, Ww - S - margin + 1)
    y0 = rng.integers(margin, Hh - S - margin + 1)
    c = geo.image_corners(S, S)
    quad = c + rng.uniform(-rho, rho, (4, 2))
    th = np.deg2rad(rng.uniform(-max_rot_deg, max_rot_deg))
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    ctr = np.array([(S - 1) / 2, (S - 1) / 2])
    quad = (quad - ctr) @ R.T + ctr  # in the target's frame
    H = geo.dlt(c, quad)  # tgt_H_src
    img_H_tgt = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], np.float64)
    src = cv2.warpPerspective(img, img_H_tgt @ H, (S, S), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
    tgt = img[y0:y0 + S, x0:x0 + S].copy()
    return src, tgt, H


# ----------------------------------------------------------------------------------------------
# statistics


def stats(errors, seconds=None) -> dict:
    e = np.asarray(errors, np.float64)
    return {"mace": e.mean(), "median": np.median(e), "p90": np.percentile(e, 90), "lt1": np.mean(e < 1),
            "lt3": np.mean(e < 3), "ms": None if seconds is None else seconds * 1000 / len(e)}


def fmt(x, nd=2):
    if x is None:
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.{nd}f}"


def pct(x):
    return f"{100 * x:.1f} %"


def table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# 1. ECC


def run_ecc(pairs, starts, **kw):
    """ECC from each start: (errors, seconds, status counts)."""
    errs, counts = [], {}
    t0 = time.perf_counter()
    for (src, tgt, H), H0 in zip(pairs, starts):
        r = rf.refine_ecc(src, tgt, H0, **kw)
        errs.append(geo.corner_error(r.tgt_H_src, H, src.shape[0], src.shape[1]))
        counts[r.status] = counts.get(r.status, 0) + 1
    return errs, time.perf_counter() - t0, counts


def status_text(counts, n):
    keys = ("ok", "failed", "diverged", "worse")
    return " / ".join(str(counts.get(k, 0)) for k in keys)


def section_ecc_128(images, per_image, seed):
    rows, summary = [], []
    for hard in (False, True):
        pairs = protocol_pairs(images, per_image, seed, hard)
        name = "photometric + moving objects" if hard else "paper protocol"
        for r in (1.0, 2.0, 5.0):
            rng = np.random.default_rng([seed, 7, int(r * 10), hard])
            starts = [perturbed(H, r, S, S, rng) for _, _, H in pairs]
            e0 = [geo.corner_error(H0, H, S, S) for H0, (_, _, H) in zip(starts, pairs)]
            s0 = stats(e0)
            rows.append([name, fmt(r, 0), "start (no refinement)", fmt(s0["mace"], 3), fmt(s0["median"], 3),
                         pct(s0["lt1"]), "-", "-"])
            for label, kw in (("ecc (default)", {}), ("ecc, gaussFiltSize 3", {"gauss_filt_size": 3}),
                              ("ecc, gaussFiltSize 5 (OpenCV's default)", {"gauss_filt_size": 5})):
                e, sec, counts = run_ecc(pairs, starts, **kw)
                s = stats(e, sec)
                rows.append([name, fmt(r, 0), label, fmt(s["mace"], 3), fmt(s["median"], 3), pct(s["lt1"]),
                             fmt(s["ms"], 1), status_text(counts, len(pairs))])
                summary.append((name, r, s0["mace"], label, s["mace"], s["ms"]))
            log(f"ecc 128 {name} r={r} done")
    n = len(pairs)
    head = ["pairs", "start error (px)", "method", "MACE (px)", "median (px)", "< 1 px", "ms / pair",
            "kept / failed / diverged / worse"]
    return n, table(head, rows), summary


def section_ecc_full(folder, per_photo, seed):
    pairs = full_size_pairs(folder, per_photo, seed)
    rows, summary = [], []
    sizes = sorted({f"{p[1].shape[1]}x{p[1].shape[0]}" for p in pairs})
    for r128 in (1.0, 2.0, 5.0):
        rng = np.random.default_rng([seed, 11, int(r128 * 10)])
        starts = [perturbed(H, r128 * max(t.shape[:2]) / S, s.shape[1], s.shape[0], rng) for s, t, H, _ in pairs]
        trip = [(s, t, H) for s, t, H, _ in pairs]
        e0 = [geo.corner_error(H0, H, s.shape[0], s.shape[1]) for H0, (s, _, H) in zip(starts, trip)]
        s0 = stats(e0)
        rows.append([fmt(r128, 0), fmt(s0["mace"], 1), "start (no refinement)", fmt(s0["mace"], 3),
                     fmt(s0["median"], 3), pct(s0["lt1"]), "-", "-"])
        for label, kw in (("ecc (default: cap 1024, pyramid)", {}),
                          ("ecc, gaussFiltSize 5", {"gauss_filt_size": 5}),
                          ("ecc, one level (no pyramid)", {"min_level_side": 10**6}),
                          ("ecc, cap 512", {"max_side": 512})):
            e, sec, counts = run_ecc(trip, starts, **kw)
            s = stats(e, sec)
            rows.append([fmt(r128, 0), fmt(s0["mace"], 1), label, fmt(s["mace"], 3), fmt(s["median"], 3),
                         pct(s["lt1"]), fmt(s["ms"], 0), status_text(counts, len(trip))])
            summary.append(("full size", r128, s0["mace"], label, s["mace"], s["ms"]))
        log(f"ecc full r={r128} done")
    head = ["start error (px of 128)", "start error (px)", "method", "MACE (px)", "median (px)", "< 1 px",
            "ms / pair", "kept / failed / diverged / worse"]
    return len(pairs), sizes, table(head, rows), summary


# ----------------------------------------------------------------------------------------------
# 2. init


def oracle_network(R_img, tgt_wh, rng):
    """The idealised network on a pair whose true ``tgt_H_src`` is ``R_img`` (both images ``tgt_wh``):
    truth + 1 px of corner noise in the 128 frame when inside +-32 px, else the truth clipped."""
    Rm = geo.image_to_model_H(R_img, tgt_wh, tgt_wh, (S, S))
    d = geo.H_to_disp(Rm, S, S)
    if not np.all(np.isfinite(d)):
        d = np.zeros((4, 2))
    d = np.clip(d, -32, 32)
    ang = rng.uniform(0, 2 * np.pi, 4)
    d = d + np.c_[np.cos(ang), np.sin(ang)]
    return geo.model_to_image_H(geo.disp_to_H(d, S, S), tgt_wh, tgt_wh, (S, S))


def section_init(images, per_image, seed, aligner=None):
    base = [cv2.resize(im, (512, 384), interpolation=cv2.INTER_AREA) for im in images]
    sets = [("rho 32", 32, 0), ("rho 64", 64, 0), ("rho 96", 96, 0), ("rho 16 + rotation up to 180 deg", 16, 180)]
    rows, frows, confident = [], [], {}
    for name, rho, rot in sets:
        pairs = []
        for i, img in enumerate(base):
            for k in range(per_image):
                pairs.append(large_motion_pair(img, np.random.default_rng([seed, 3, i, k, rho, rot]), rho, rot))
        t0 = time.perf_counter()
        ests = [rf.feature_init(s, t) for s, t, _ in pairs]
        feat_ms = (time.perf_counter() - t0) * 1000 / len(pairs)
        conf_ok = [e.confident for e in ests]
        confident[name] = float(np.mean(conf_ok))
        fe = [geo.corner_error(e.tgt_H_src, H, S, S) for e, (_, _, H) in zip(ests, pairs) if e.confident]
        autos = [rf.choose_init(e, "auto", (S, S), (S, S))[1]["used"] == "features" for e in ests]
        frows.append([name, len(pairs), pct(np.mean(conf_ok)), fmt(np.median(fe) if fe else None, 2),
                      pct(np.mean(np.asarray(fe) < 3)) if fe else "-", pct(np.mean(autos)), fmt(feat_ms, 1)])
        for mode in ("identity", "features", "auto"):
            for refine in ("none", "ecc"):
                rng = np.random.default_rng([seed, 5, rho, rot])
                errs = []
                for e, (s, t, H) in zip(ests, pairs):
                    if aligner is None:
                        pre, _ = rf.choose_init(e, mode, (S, S), (S, S))
                        R = H if pre is None else geo.compose(H, geo.invert(pre))
                        Hn = oracle_network(R, (S, S), rng)
                        Hest = Hn if pre is None else geo.compose(Hn, pre)
                        if refine == "ecc":
                            Hest = rf.refine_ecc(s, t, Hest).tgt_H_src
                    else:
                        try:
                            Hest = aligner.align(s, t, init=mode, refine=refine, confidence="none").tgt_H_src
                        except Exception:
                            Hest = np.eye(3)
                    errs.append(geo.corner_error(Hest, H, S, S))
                st = stats(errs)
                rows.append([name, mode, refine, fmt(st["mace"], 2), fmt(st["median"], 2), pct(st["lt1"]),
                             pct(st["lt3"])])
        log(f"init {name} done")
    fhead = ["pairs", "n", "features confident", "feature ACE median (px, confident)",
             "feature ACE < 3 px (confident)", "auto picks features", "features ms / pair"]
    head = ["pairs", "init", "refine", "MACE (px)", "median (px)", "< 1 px", "< 3 px"]
    return table(fhead, frows), table(head, rows), confident


def decide(ecc_summary, confident) -> str:
    """The defaults' rationale, written from the measured numbers (so a re-run keeps it true)."""
    default = [x for x in ecc_summary if x[3].startswith("ecc (default")]
    better = [x for x in default if x[4] < x[2]]
    lines = []
    by = lambda name: [(a, r, s0, m, ms) for a, r, s0, lab, m, ms in default if a == name]  # noqa: E731
    parts = []
    # The other variants against the default, setting by setting.
    settings = {(x[0], x[1]): {} for x in ecc_summary}
    for a, r, _, lab, m, _ in ecc_summary:
        settings[(a, r)][lab] = m
    def mace_of(v, key):
        return next(m for k, m in v.items() if key in k)

    gauss_best = sum(1 for v in settings.values()
                     if all(mace_of(v, "ecc (default") <= m for k, m in v.items() if "gaussFiltSize" in k))
    pyr = [v for v in settings.values() if any("no pyramid" in k for k in v)]
    pyr_worse = sum(1 for v in pyr if mace_of(v, "no pyramid") > mace_of(v, "ecc (default"))
    for name in ("paper protocol", "photometric + moving objects", "full size"):
        xs = by(name)
        if xs:
            parts.append(f"{name}: MACE {', '.join(fmt(x[2], 0) for x in xs)} px -> "
                         f"{', '.join(fmt(x[3], 3) for x in xs)} px at about "
                         f"{fmt(float(np.median([x[4] for x in xs])), 0)} ms per pair")
    lines.append(f"* **ECC (`--refine ecc`).** With the default settings ECC lowered the "
                 f"corner error in {len(better)} of the {len(default)} settings of section 1 ("
                 + "; ".join(parts) + "). The guard's verdicts are in the last column. `ihn align`'s default refinement is "
                 "the full-resolution stage (`--refine fullres`, measured in the README's section on the images' own "
                 "resolution); `--refine none` skips refinement; "
                 f"a bare model name in `ihn compare` and `ihn bench` measures the network alone. gaussFiltSize {rf.GAUSS_FILT_SIZE} gave the lowest MACE of the "
                 f"gaussFiltSize variants in {gauss_best} of the {len(settings)} settings; ECC without the pyramid "
                 f"was worse than with it in {pyr_worse} of the {len(pyr)} full-size settings.")
    lines.append("* **`--init` stays `identity` by default.** Features cost a SIFT pass on every pair and only "
                 "matter beyond the training range, where they were confident on "
                 + ", ".join(f"{pct(v)} ({k})" for k, v in confident.items() if k != "rho 32")
                 + " of the 128 px pairs: use `--init auto` (or `features`) for large motion and rotations. "
                 "SIFT on 128 px crops whose corners moved by half to three quarters of the crop finds few "
                 "matches; that, not the network, bounds what `auto` gains there.")
    return "\n".join(lines)


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else the machine type."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--val", default="../shared/photos/val")
    p.add_argument("--per-image", type=int, default=8, help="pairs per validation photo (128 px sets)")
    p.add_argument("--seed", type=int, default=RNG_SEED)
    p.add_argument("--weights", default=None, help="a trained weights file for the init section")
    p.add_argument("--out", default="docs/refine.md")
    p.add_argument("--conditions", default="a training job was sharing them, so the times are upper bounds",
                   help="what else ran on the machine, for the header")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    images, _ = data.load_folder(args.val)
    if args.weights:
        aligner = Aligner.from_file(args.weights, engine="torch", device="cpu", pipeline=NETWORK)
        model_note = f"trained weights `{args.weights}`"
    else:
        torch.manual_seed(0)
        cfg = dict(PRESETS["ihn-1s"])
        aligner = Aligner(build_model(cfg), cfg, name="ihn-1s (random init)", device="cpu", pipeline=NETWORK)
        model_note = "a random-init ihn-1s (no trained weights were available)"

    t_start = time.perf_counter()
    n128, ecc128, sum128 = section_ecc_128(images, args.per_image, args.seed)
    nfull, sizes, eccfull, sumfull = section_ecc_full(args.val, 3, args.seed)
    feat_table, init_table, confident = section_init(images, max(1, args.per_image // 2), args.seed,
                                          aligner if args.weights else None)
    total = time.perf_counter() - t_start

    shown = list(argv or sys.argv[1:])
    if "--out" in shown:  # where the page goes is not part of what it measures
        i = shown.index("--out")
        del shown[i : i + 2]
    cmd = "OMP_NUM_THREADS=1 python scripts/measure_refine.py " + " ".join(shlex.quote(a) for a in shown)
    init_who = (f"the real pipeline with {model_note}" if args.weights else
                "an **oracle** in place of the network (no trained weights were available): it answers the true "
                "residual plus 1 px of corner noise (128 frame) when every corner coordinate of the residual is "
                "within +-32 px (the training range), and the truth clipped to +-32 px otherwise")
    decisions = decide(sum128 + sumfull, confident)
    doc = f"""# ECC refinement and the feature-based init: measurements

Produced by `scripts/measure_refine.py`; every number below comes from this command, run on
{cpu_name()} with 1 thread ({os.cpu_count()} CPUs; {args.conditions}), OpenCV {cv2.__version__}, torch {torch.__version__}, in {total:.0f} s:

```
{cmd.strip()}
```

Validation photos: the {len(images)} photos of `{args.val}` (never trained on), resized to 320x240 for the 128 px protocol.
Errors are the average corner error (ACE, target pixels) against the known homography; MACE is
its mean over the set, `< 1 px` the share of pairs under 1 px.

## 1. ECC refinement from a controlled start

The start is the ground truth with each corner moved exactly r px in a random direction (so the
start's ACE is r): a stand-in for the network's estimate. `kept / failed / diverged / worse`
counts the guard's verdicts (`refine_status`); a pair that is not kept keeps its start.
Default settings: `gaussFiltSize` {rf.GAUSS_FILT_SIZE}, at most {rf.ECC_ITERS} iterations per level,
epsilon {rf.ECC_EPS:g}, working long side capped at {rf.MAX_SIDE} px, pyramid levels while the
coarsest long side is >= {rf.MIN_LEVEL_SIDE} px, divergence limit {rf.MAX_SHIFT_MODEL_PX:g} px of
the 128 frame (scaled to the target's long side).

### 128 x 128 pairs ({n128} per set, `data.eval_pairs`, seed {args.seed})

"paper protocol" is `data.eval_pairs` with the default `PairOptions()` (rho 32); "photometric +
moving objects" is `data.PairSource` with `photometric=True, moving_objects=True, blur=0.5,
noise=0.5` (1-3 pasted patches of other photos on the source, independent brightness / contrast /
gamma / colour on each side, a Gaussian blur and Gaussian noise each with probability 0.5).

{ecc128}

### Full-size photos ({nfull} pairs: the validation photos with a long side >= 1000 px, {', '.join(sizes)})

The target is the photo at its own size, the source the photo warped by a known H (corners moved
up to 12.5 % of each side, mirrored border). The start error is given in px of the network's 128
frame (what an error of the network at 128 px becomes at full size) and in full-size px.

{eccfull}

## 2. Feature-based init on large motion

128 x 128 pairs cut from the validation photos resized to 512x384: corners moved up to rho px,
and for the last set rotated about the centre by up to +-180 degrees. Features: SIFT + ratio 0.75
+ RANSAC 3 px; "confident" = at least {rf.FEATURE_MIN_INLIERS} inliers and 25 % of the matches and a
proper homography. `auto` uses them when they move a corner by more than {rf.AUTO_MOTION_PX:g} px.

{feat_table}

Final accuracy with {init_who}.

{init_table}

## Decisions drawn from these tables

{decisions}
"""
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    from ihn_cli.atomic import atomic_write

    with atomic_write(args.out, "w") as f:
        f.write(doc)
    print(doc)


if __name__ == "__main__":
    main()
