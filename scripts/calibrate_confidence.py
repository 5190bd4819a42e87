"""Calibrate the confidence score: P(mean corner error < 1 px in the target's pixels) from its measurements.

    OMP_NUM_THREADS=1 python scripts/calibrate_confidence.py --val DIR [--model ihn-1s] [--cache FILE]
        [--out docs/confidence.md] [--plot docs/confidence_reliability.png]

What it does, every figure in the output from this run:

1. Pairs from the photos of ``--val``, three sets:
   * ``synthetic``: the ``ihn compare`` protocol (``evaluate.synthetic_pairs``: 320x240, 128x128
     crops, rho 32, seed 1234), the first 5 of its 10 pairs per photo;
   * ``fullres``: each photo at its own size (2 pairs) and upscaled 2x (1 pair), the source
     warped by a homography moving the corners by up to 25 % of the image's size, independent
     gain / gamma on each side, sensor noise, an occasional blur, JPEG at quality 60-90, and on
     half the pairs one or two patches of another photo pasted on the source (moving objects);
   * ``unrelated``: a photo and another photo (1 per photo, resized to its size).
2. Every pair aligned twice with ``--model``: as ``ihn align`` does by default
   (``ihn_cli.pipeline.DEFAULT``) and the network alone (one pass, no refinement), both with ``confidence="full"``; the answer's
   corner error (``evaluate.corner_errors``, target px) and the confidence measurements
   (``ihn_cli.confidence.assess``) are recorded.
3. A logistic regression of ``error < 1 px`` on the measurements (``confidence.features``), one for
   ``fast`` mode and one for ``full`` (which adds the forward-backward error), fitted on the pairs
   of the photos with an even index (sorted by name) and reported on the pairs of the odd ones
   (held out) and on all; a reliability diagram of the held-out pairs; the ``--min-confidence``
   rule (reject >= 95 % of the answers worse than 3 px, keep >= 99 % of those under 1 px) at the
   threshold chosen on the fit half.

The coefficients it prints are the ones ``ihn_cli.confidence`` holds. No network is trained here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time

import cv2
import numpy as np

cv2.setNumThreads(1)  # the pairs are measured one at a time; OpenCV's threads only contend

from ihn_cli import confidence as conf
from ihn_cli import data
from ihn_cli import geometry as geo
from ihn_cli.api import Aligner
from ihn_cli.evaluate import corner_errors, synthetic_pairs

# "default": the aligner's own steps (ihn_cli.pipeline.DEFAULT, what ihn align runs); "network": the network alone.
CONFIGS = {"default": {}, "network": dict(passes=1, refine="none")}
SEED = 0


# ----------------------------------------------------------------------------------------------
# pairs: (set, photo index, src RGB uint8, tgt, tgt_H_src)


def random_H(w: int, h: int, frac: float, rng) -> np.ndarray:
    """``tgt_H_src`` moving each of the ``w x h`` source's corners by up to ``frac`` of the size."""
    c = geo.image_corners(h, w)
    return geo.dlt(c, c + rng.uniform(-frac, frac, (4, 2)) * [w, h])


def degrade(img: np.ndarray, rng) -> np.ndarray:
    """Gain, gamma, noise, an occasional blur and JPEG (quality 60-90): RGB uint8 -> RGB uint8."""
    f = img.astype(np.float32) / 255.0
    f = np.clip(f * rng.uniform(0.75, 1.25), 0, 1) ** rng.uniform(0.75, 1.35)
    if rng.random() < 0.3:
        f = cv2.GaussianBlur(f, (0, 0), rng.uniform(0.5, 1.5))
    f = f + rng.normal(0, rng.uniform(0, 4) / 255.0, f.shape)
    u8 = np.clip(np.round(f * 255), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(60, 91))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()


def paste_objects(img: np.ndarray, others: list, rng) -> np.ndarray:
    """One or two patches of other photos (10-25 % of the size) pasted on ``img``."""
    out = img.copy()
    h, w = img.shape[:2]
    for _ in range(rng.integers(1, 3)):
        o = others[rng.integers(len(others))]
        ph, pw = int(h * rng.uniform(0.1, 0.25)), int(w * rng.uniform(0.1, 0.25))
        y, x = rng.integers(0, max(1, o.shape[0] - ph)), rng.integers(0, max(1, o.shape[1] - pw))
        patch = cv2.resize(o[y:y + ph, x:x + pw], (pw, ph))
        y, x = rng.integers(0, h - ph), rng.integers(0, w - pw)
        out[y:y + ph, x:x + pw] = patch
    return out


def fullres_pairs(photos: list, rng) -> list:
    out = []
    for i, p in enumerate(photos):
        others = [q for j, q in enumerate(photos) if j != i]
        for scale, n in ((1, 2), (2, 1)):
            tgt0 = p if scale == 1 else cv2.resize(p, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
            h, w = tgt0.shape[:2]
            for _ in range(n):
                H = random_H(w, h, rng.uniform(0.02, 0.25), rng)
                src = cv2.warpPerspective(tgt0, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                          borderMode=cv2.BORDER_REFLECT)
                if rng.random() < 0.5:
                    src = paste_objects(src, others, rng)
                out.append(("fullres", i, degrade(src, rng), degrade(tgt0, rng), H))
        for _ in range(1):  # unrelated: another photo as the source
            j = (i + 1 + rng.integers(len(photos) - 1)) % len(photos)
            h, w = p.shape[:2]
            src = cv2.resize(photos[j], (w, h), interpolation=cv2.INTER_AREA)
            out.append(("unrelated", i, degrade(src, rng), degrade(p, rng), random_H(w, h, 0.1, rng)))
    return out


def all_pairs(val: str) -> list:
    rng = np.random.default_rng(SEED)
    names = data.list_images(val)
    photos = [data._read_rgb(f) for f in names]
    small, _ = data.load_folder(val)
    syn = synthetic_pairs(small, 10, 1234)
    pairs = [("synthetic", k // 10, s, t, H) for k, (s, t, H) in enumerate(zip(syn.src, syn.tgt, syn.H_gt))
             if k % 10 < 5]
    return pairs + fullres_pairs(photos, rng)


# ----------------------------------------------------------------------------------------------
# measuring


def measure(aligner: Aligner, pairs: list, cache=None) -> list[dict]:
    rows = []
    t0 = time.perf_counter()
    for n, (kind, photo, src, tgt, H) in enumerate(pairs):
        for cfg, kw in CONFIGS.items():
            try:
                res = aligner.align(src, tgt, confidence="full", **kw)
            except Exception as e:  # an estimate that fails is not scored
                print(f"pair {n} ({kind}) {cfg}: {e}", file=sys.stderr)
                continue
            err = float(corner_errors(res.tgt_H_src, H, (src.shape[1], src.shape[0]))[0])
            c = res.confidence
            rows.append({"set": kind, "photo": photo, "config": cfg, "error": err, "refine_status": res.refine_status,
                         "tgt_wh": [tgt.shape[1], tgt.shape[0]], "tgt_H_src": res.tgt_H_src.tolist(), **c.to_dict()})
            if cache is not None:
                cache.write(json.dumps(rows[-1]) + "\n")
                cache.flush()
        if n % 50 == 0:
            print(f"{n}/{len(pairs)} pairs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return rows


# ----------------------------------------------------------------------------------------------
# fitting


def fit_logistic(X: np.ndarray, y: np.ndarray, ridge: float = 1e-3, steps: int = 100) -> np.ndarray:
    """Newton's method on the log-likelihood with a small ridge (the intercept not penalised)."""
    A = np.c_[np.ones(len(X)), X]
    b = np.zeros(A.shape[1])
    R = ridge * np.eye(A.shape[1])
    R[0, 0] = 0
    for _ in range(steps):
        p = 1 / (1 + np.exp(-A @ b))
        g = A.T @ (p - y) + R @ b
        Hs = A.T @ (A * (p * (1 - p))[:, None]) + R
        step = np.linalg.solve(Hs, g)
        b -= step
        if np.abs(step).max() < 1e-10:
            break
    return b


def rule(score, err, tau) -> dict:
    good, bad = err < 1.0, err > 3.0
    return {"threshold": float(tau), "kept_under_1px": float(np.mean(score[good] >= tau)),
            "rejected_over_3px": float(np.mean(score[bad] < tau)), "n_under_1px": int(good.sum()),
            "n_over_3px": int(bad.sum())}


def choose_threshold(score, err, keep: float = 0.995) -> float:
    """The highest threshold that keeps ``keep`` of the answers under 1 px (on the fit half),
    rounded down to two decimals (the value one types)."""
    s = np.sort(score[err < 1.0])
    return float(np.floor(s[int(np.floor((1 - keep) * len(s)))] * 100) / 100)


def reliability(score, y, bins: int = 10) -> list:
    out = []
    edges = np.linspace(0, 1, bins + 1)
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (score >= lo) & ((score < hi) if hi < 1 else (score <= hi))
        if m.any():
            out.append((float(lo), float(hi), int(m.sum()), float(score[m].mean()), float(y[m].mean())))
    return out


def draw_reliability(path: str, curves: dict) -> None:
    """A reliability diagram (predicted probability vs observed frequency, per bin) as a PNG."""
    W, H, L, B, T, Rm = 900, 760, 90, 80, 50, 230
    img = np.full((H, W, 3), 255, np.uint8)
    pw, ph = W - L - Rm, H - B - T
    X = lambda v: int(L + v * pw)  # noqa: E731
    Y = lambda v: int(T + (1 - v) * ph)  # noqa: E731
    font = cv2.FONT_HERSHEY_SIMPLEX
    for v in np.linspace(0, 1, 6):
        cv2.line(img, (X(v), Y(0)), (X(v), Y(1)), (225, 225, 225), 1)
        cv2.line(img, (X(0), Y(v)), (X(1), Y(v)), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.1f}", (X(v) - 14, Y(0) + 22), font, 0.5, (60, 60, 60), 1, cv2.LINE_AA)
        cv2.putText(img, f"{v:.1f}", (X(0) - 40, Y(v) + 5), font, 0.5, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (X(0), Y(1)), (X(1), Y(0)), (80, 80, 80), 1)
    cv2.line(img, (X(0), Y(0)), (X(1), Y(1)), (150, 150, 150), 1, cv2.LINE_AA)
    colors = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214)]
    for (name, rows), col in zip(curves.items(), colors):
        pts = [(X(p), Y(o)) for _, _, n, p, o in rows]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for (x, y), (_, _, n, _, _) in zip(pts, rows):
            cv2.circle(img, (x, y), int(3 + 2 * np.log10(n + 1)), col, -1, cv2.LINE_AA)
        k = list(curves).index(name)
        cv2.line(img, (W - Rm + 15, T + 20 + 24 * k), (W - Rm + 40, T + 20 + 24 * k), col, 3)
        cv2.putText(img, name, (W - Rm + 48, T + 25 + 24 * k), font, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
    cv2.putText(img, "confidence score (predicted P(error < 1 px))", (L + 80, H - 25), font, 0.6, (30, 30, 30), 1,
                cv2.LINE_AA)
    cv2.putText(img, "observed share under 1 px", (10, T - 20), font, 0.6, (30, 30, 30), 1, cv2.LINE_AA)
    cv2.putText(img, "dot size: pairs in the bin", (W - Rm + 15, T + 130), font, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
    tmp = path + ".tmp.png"
    cv2.imwrite(tmp, img)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--val", required=True)
    ap.add_argument("--model", default="ihn-1s")
    ap.add_argument("--cache", default=None, help="measurements as JSON lines (read when it exists, else written)")
    ap.add_argument("--out", default=None, help="a Markdown report (default: stdout only)")
    ap.add_argument("--plot", default=None, help="the reliability diagram, PNG")
    args = ap.parse_args()
    if args.cache and os.path.exists(args.cache):
        rows = [json.loads(line) for line in open(args.cache)]
    else:
        aligner = Aligner.from_pretrained(args.model)
        pairs = all_pairs(args.val)
        with open(args.cache + ".part" if args.cache else os.devnull, "w") as f:
            rows = measure(aligner, pairs, f)
        if args.cache:
            os.replace(args.cache + ".part", args.cache)
    report(rows, args)


def report(rows: list, args) -> None:
    err = np.array([r["error"] for r in rows])
    y = (err < 1.0).astype(np.float64)
    held = np.array([r["photo"] % 2 == 1 for r in rows])
    sets = np.array([r["set"] for r in rows])
    cpu = platform.processor() or platform.machine()
    argv = [a for k, a in enumerate(sys.argv) if a != "--cache" and (k == 0 or sys.argv[k - 1] != "--cache")]
    lines = ["# Confidence calibration", "", f"Command: `OMP_NUM_THREADS=1 python {' '.join(shlex.quote(a) for a in argv)}`",
             "", "The score (`confidence.score` in every answer) estimates the probability that the answer's mean "
             "corner error is under 1 px in the target's pixels; this measures how well it does on pairs of the "
             "validation photos (nothing here trains the network; the calibration's few coefficients are fitted "
             "on half of the photos' pairs and reported on the other half).", "",
             f"{len(rows)} answers of model {args.model} ({cpu}); error = mean corner error in the target's pixels. "
             "Fit: the pairs of the photos with an even index; held out: the odd ones.", ""]
    lines.append("| set | answers | under 1 px | 1-3 px | over 3 px |")
    lines.append("| --- | ---: | ---: | ---: | ---: |")
    for name in ("synthetic", "fullres", "unrelated"):
        e = err[sets == name]
        lines.append(f"| {name} | {len(e)} | {(e < 1).sum()} | {((e >= 1) & (e <= 3)).sum()} | {(e > 3).sum()} |")
    lines.append("")
    curves, coefs = {}, {}
    for mode in ("fast", "full"):
        usable = np.array([mode == "fast" or r["fb_error_px"] is not None for r in rows])
        n_f = len(conf.FEATURES) + (mode == "full")
        X = np.array([conf.features(r, mode) if u else [0.0] * n_f for r, u in zip(rows, usable)])
        fit = ~held & usable
        b = fit_logistic(X[fit], y[fit])
        coefs[mode] = b
        score = np.where(usable, 1 / (1 + np.exp(-(np.c_[np.ones(len(X)), X] @ b))), 0.0)
        score[np.array([r["overlap"] < conf.MIN_OVERLAP for r in rows])] = 0.0
        tau = choose_threshold(score[~held], err[~held])
        lines += [f"## `{mode}` mode", "",
                  f"Coefficients (intercept, {', '.join(FEATURE_NAMES[:X.shape[1]])}): "
                  f"`{tuple(round(float(v), 4) for v in b)}`", "",
                  f"`--min-confidence {tau:.2f}` (chosen on the fit half: the highest threshold that keeps 99.5 % "
                  "of its answers under 1 px, rounded down; the rule asks for >= 99 % of the answers under 1 px "
                  "kept and >= 95 % of those worse than 3 px rejected):", "",
                  "| pairs | kept under 1 px | rejected over 3 px | mean score / share under 1 px |",
                  "| --- | --- | --- | --- |"]
        for part, m in (("fit half", ~held), ("held-out half", held), ("all", np.ones_like(held))):
            r = rule(score[m], err[m], tau)
            lines.append(f"| {part} | {100 * r['kept_under_1px']:.1f} % of {r['n_under_1px']} | "
                         f"{100 * r['rejected_over_3px']:.1f} % of {r['n_over_3px']} | "
                         f"{score[m].mean():.3f} / {y[m].mean():.3f} |")
        lines += ["", "Reliability, held-out half (bin: answers, mean score, share under 1 px):", ""]
        rel = reliability(score[held], y[held])
        curves[f"{mode}, held out"] = rel
        lines += [f"- {lo:.1f}-{hi:.1f}: {n}, {p:.3f}, {o:.3f}" for lo, hi, n, p, o in rel] + [""]
    print("\n".join(lines))
    print("CALIBRATION = {" + ", ".join(f'"{m}": {tuple(round(float(v), 4) for v in b)}' for m, b in coefs.items())
          + "}")
    if args.out:
        with open(args.out + ".tmp", "w") as f:
            f.write("\n".join(lines) + "\n")
        os.replace(args.out + ".tmp", args.out)
    if args.plot:
        draw_reliability(args.plot, curves)


FEATURE_NAMES = [*conf.FEATURES, f"log({conf.FB_FLOOR_MODEL_PX} + fb in px of 128)"]


if __name__ == "__main__":
    main()
