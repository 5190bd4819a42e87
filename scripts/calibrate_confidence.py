"""Calibrate the confidence score: P(mean corner error < 1 px in the target's pixels) from its evidence.

    OMP_NUM_THREADS=1 python scripts/calibrate_confidence.py --val DIR --write [--model ihn-1s]
        [--cache FILE] [--check-wide SEED]

What it does, every figure in its output from this run:

1. Pairs from the photos of ``--val``, three sets:
   * ``synthetic``: the ``ihn compare`` protocol (``evaluate.synthetic_pairs``: 320x240 photos,
     128x128 crops, rho 32, seed 1234), 10 pairs per photo;
   * ``fullres``: the ``ihn compare --protocol fullres`` pairs (``ihn_cli.evaluate.fullres_protocol``:
     crops at the photo's own resolution, corners moved by up to 25 %, lighting, gamma, blur,
     noise, JPEG, people-sized objects pasted on the source), 3 per photo, and 1 per photo of the
     photos upscaled 2x;
   * ``wide``: the ``ihn compare --protocol wide`` pairs (``ihn_cli.evaluate.wide_protocol``: two
     viewpoints, rotation up to 180 degrees, zoom 1/3 to 3, tilt up to 60 degrees), 24 of seed 2027,
     the error on the grid of the overlap as that protocol measures it;
   * ``unrelated``: the target of a ``fullres`` pair and the source of another photo's pair
     (resized to the target's size), 1 per photo.
2. Every pair aligned twice with ``--model``: as ``ihn align`` does by default
   (``ihn_cli.pipeline.DEFAULT``) and the network alone (one pass, no refinement); the answer's
   corner error (``evaluate.corner_errors``, target px), what the refinement said
   (``refine_status``, ``refine_stats``) and every confidence measurement
   (``confidence.measure``, the fine-scale ones included, and the forward-backward error).
3. For each kind of evidence (``confidence.evidence_of``), a logistic regression of
   ``error < 1 px`` on ``confidence.features`` (a small ridge; a weight whose sign contradicts
   the feature's meaning is held at 0, so that the score is monotone in the evidence). Reported:
   in sample (fitted and scored on all the pairs) and cross-validated by photo (6 folds; every
   crop of a photo in the same fold; each pair scored by coefficients, and a threshold, fitted
   without its photo); a reliability diagram of the cross-validated scores; the ``--min-confidence``
   rule (keep >= 99 % of the answers under 1 px, reject >= 95 % of those worse than 3 px); what
   other measurements would add (cross-validated log-loss); the score's cost on a 1024x768 pair.

``--check-wide SEED``: 24 wide pairs of another seed, never fitted on, scored by the fitted
coefficients and judged by the chosen threshold (the status ``ok`` or not).

``--write`` puts the coefficients and the threshold into ``src/ihn_cli/confidence.py``
(``CALIBRATION``, ``OK_SCORE``), the report into ``docs/confidence.md`` and the diagram into ``docs/confidence_reliability.png``.
No network is trained here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shlex
import sys
import time

import cv2
import numpy as np

cv2.setNumThreads(1)  # the pairs are measured one at a time; OpenCV's threads only contend

from ihn_cli import confidence as conf
from ihn_cli import data
from ihn_cli.api import Aligner
from ihn_cli.evaluate import corner_errors, point_errors, synthetic_pairs
from ihn_cli.evaluate.fullres_protocol import fullres_pairs, pairs_of_size
from ihn_cli.evaluate.wide_protocol import wide_pairs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONF_PY = os.path.join(ROOT, "src", "ihn_cli", "confidence.py")
DOC = os.path.join(ROOT, "docs", "confidence.md")
PLOT = os.path.join(ROOT, "docs", "confidence_reliability.png")

# "default": the aligner's own steps (ihn_cli.pipeline.DEFAULT, what ihn align runs); "network": the network alone.
CONFIGS = {"default": {}, "network": dict(passes=1, refine="none")}
SYNTHETIC_PER_PHOTO, SYNTHETIC_SEED = 10, 1234
FULLRES_PER_PHOTO, UPSCALED_PER_PHOTO, FULLRES_SEED = 3, 1, 7
#: The wide protocol's pairs in the fit: its development seed (the held-out seed is only checked, ``--check-wide``).
WIDE_PAIRS, WIDE_SEED = 24, 2027
SETS = ("synthetic", "fullres", "wide", "unrelated")
FOLDS, FOLD_SEED = 6, 0
RIDGE = 0.1
#: The rule: keep >= KEEP of the answers under 1 px, reject >= REJECT of those worse than 3 px.
KEEP, REJECT = 0.99, 0.95
#: The threshold is chosen to keep this share of the fit pairs' answers under 1 px (a margin over KEEP).
KEEP_CHOOSE = 0.997
#: A kind of evidence is fitted only with at least this many answers on each side of 1 px; else its
#: coefficients stay as shipped (a fit with no wrong answer would trust every such answer alike).
MIN_EACH = 5
#: The sign each feature's weight must have (the score rises with the evidence of a good answer).
SIGNS = {"fullres": (1, -1, 1, 1), "photometric": (1, 1, 1)}


# ----------------------------------------------------------------------------------------------
# pairs: (set, photo index, src RGB uint8, tgt, tgt_H_src, the source points of the error or None: the corners)


def photo_of(name: str) -> int:
    """The photo index in a ``fullres_pairs`` name, ``"photo I pair J"``."""
    return int(name.split()[1])


def all_pairs(val: str) -> list:
    photos = [data._read_rgb(f) for f in data.list_images(val)]
    small, _ = data.load_folder(val)
    syn = synthetic_pairs(small, SYNTHETIC_PER_PHOTO, SYNTHETIC_SEED)
    pairs = [("synthetic", k // SYNTHETIC_PER_PHOTO, s, t, H, None)
             for k, (s, t, H) in enumerate(zip(syn.src, syn.tgt, syn.H_gt))]
    n = len(photos)
    src, tgt, Hs, names = fullres_pairs(photos, FULLRES_PER_PHOTO * n, FULLRES_SEED)
    pairs += [("fullres", photo_of(nm), s, t, H, None) for s, t, H, nm in zip(src, tgt, Hs, names)]
    up = fullres_pairs(photos, UPSCALED_PER_PHOTO * n, FULLRES_SEED + 1, upscale=2.0)
    pairs += [("fullres", photo_of(nm), s, t, H, None) for s, t, H, nm in zip(*up)]
    pairs += wide_set(photos, WIDE_PAIRS, WIDE_SEED)
    # Unrelated: each photo's first target with the next photo's first source (the first n pairs
    # are n different photos, in a seeded order).
    for k in range(n):
        t, other = tgt[k], src[(k + 1) % n]
        s = cv2.resize(other, (t.shape[1], t.shape[0]), interpolation=cv2.INTER_AREA)
        pairs.append(("unrelated", photo_of(names[k]), s, t, Hs[k], None))
    return pairs


def wide_set(photos: list, n: int, seed: int) -> list:
    """The ``ihn compare --protocol wide`` pairs, their error on the grid of the overlap, as that protocol's."""
    src, tgt, Hs, names, points, _ = wide_pairs(photos, n, seed)
    return [("wide", photo_of(nm), s, t, H, p) for s, t, H, nm, p in zip(src, tgt, Hs, names, points)]


# ----------------------------------------------------------------------------------------------
# measuring


def measure(aligner: Aligner, pairs: list, cache) -> list[dict]:
    rows = []
    t0 = time.perf_counter()
    for n, (kind, photo, src, tgt, H, points) in enumerate(pairs):
        src_gray, tgt_gray = cv2.cvtColor(src, cv2.COLOR_RGB2GRAY), cv2.cvtColor(tgt, cv2.COLOR_RGB2GRAY)
        for cfg, kw in CONFIGS.items():
            try:
                res = aligner.align(src, tgt, confidence="full", **kw)
            except Exception as e:  # an estimate that fails is not scored
                print(f"pair {n} ({kind}) {cfg}: {e}", file=sys.stderr)
                continue
            err = float(corner_errors(res.tgt_H_src, H, (src.shape[1], src.shape[0]))[0] if points is None
                        else point_errors(res.tgt_H_src[None], H[None], [points])[0])
            m = conf.measure(src_gray, tgt_gray, res.tgt_H_src, fine=True)  # every measurement, whatever the evidence
            m["fb_error_px"] = res.confidence.fb_error_px
            m["tgt_H_src"] = res.tgt_H_src.tolist()
            rows.append({"set": kind, "photo": photo, "config": cfg, "error": err,
                         "tgt_wh": [tgt.shape[1], tgt.shape[0]],
                         "refine_status": res.refine_status, "refine_stats": res.refine_stats,
                         "score": res.confidence.score, "status": res.status, **m})
            cache.write(json.dumps(rows[-1]) + "\n")
            cache.flush()
        if n % 50 == 0:
            print(f"{n}/{len(pairs)} pairs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return rows


def evidence(r: dict) -> str:
    return conf.evidence_of(None if r["refine_stats"] is None else {"status": r["refine_status"], **r["refine_stats"]})


def inputs(r: dict) -> dict:
    """A row as ``confidence.features`` reads it."""
    return {**(r["refine_stats"] or {}), **r}


# Measurements that the score does not use, tried as one more feature (cross-validated log-loss).
def _log_fb(r):
    return None if r["fb_error_px"] is None else float(np.log(0.05 + r["fb_error_px"] * 128.0 / max(r["tgt_wh"])))


CANDIDATES = {
    "log(0.05 + fb in px of 128)": _log_fb,
    "ncc": lambda r: r["ncc"],
    "ncc_fine": lambda r: r["ncc_fine"],
    "ncc_fine_min": lambda r: r["ncc_fine_min"],
    # Already in the photometric features: tried with the refinement's evidence.
    "ncc_fine_peak": lambda r: r["ncc_fine_peak"] if evidence(r) == "fullres" else None,
    "ncc_fine_peak_min": lambda r: r["ncc_fine_peak_min"] if evidence(r) == "fullres" else None,
}


# ----------------------------------------------------------------------------------------------
# fitting


def fit_logistic(X: np.ndarray, y: np.ndarray, ridge: float = RIDGE, steps: int = 100) -> np.ndarray:
    """Newton's method on the log-likelihood with a small ridge (the intercept's much smaller: it
    only keeps the fit finite when every answer of a fold is on one side)."""
    A = np.c_[np.ones(len(X)), X]
    b = np.zeros(A.shape[1])
    R = ridge * np.eye(A.shape[1])
    R[0, 0] = 1e-3
    for _ in range(steps):
        p = 1 / (1 + np.exp(-A @ b))
        g = A.T @ (p - y) + R @ b
        Hs = A.T @ (A * (p * (1 - p))[:, None]) + R
        step = np.linalg.solve(Hs, g)
        b -= step
        if np.abs(step).max() < 1e-10:
            break
    return b


def fit_signed(X: np.ndarray, y: np.ndarray, signs) -> np.ndarray:
    """:func:`fit_logistic` with each weight's sign as ``signs`` says: a weight of the wrong sign
    is held at 0 and the rest refitted, until none is."""
    free = np.ones(X.shape[1], bool)
    while True:
        b = np.zeros(X.shape[1] + 1)
        b[np.r_[True, free]] = fit_logistic(X[:, free], y)
        wrong = free & (b[1:] * np.asarray(signs) < 0)
        if not wrong.any():
            return b
        free &= ~wrong


def predict(b: np.ndarray, X: np.ndarray) -> np.ndarray:
    return 1 / (1 + np.exp(-(b[0] + X @ b[1:])))


def log_loss(p, y) -> float:
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def fit_all(X: list, kinds: np.ndarray, y: np.ndarray, use: np.ndarray, signed: bool = True) -> dict:
    """Coefficients per kind of evidence, fitted on the rows ``use`` (the shipped ones, ``confidence.CALIBRATION``,
    for a kind with fewer than :data:`MIN_EACH` answers on one side of 1 px: see :func:`fittable`)."""
    out = {}
    for e in conf.EVIDENCE:
        m = use & (kinds == e)
        if not fittable(y[m]):
            out[e] = np.asarray(conf.CALIBRATION[e], np.float64)
            continue
        Xe = np.array([x for x, k in zip(X, m) if k])
        out[e] = fit_signed(Xe, y[m], SIGNS[e]) if signed else fit_logistic(Xe, y[m])
    return out


def fittable(y: np.ndarray) -> bool:
    """Whether answers labelled ``y`` (1: under 1 px) have :data:`MIN_EACH` on each side."""
    return min(int(y.sum()), int(len(y) - y.sum())) >= MIN_EACH


def score_all(coefs: dict, X: list, kinds: np.ndarray, overlap_ok: np.ndarray) -> np.ndarray:
    """Every row's score (0 where the overlap is too small, as ``confidence.score``)."""
    s = np.array([predict(coefs[k], np.asarray(x, np.float64)[None])[0] for x, k in zip(X, kinds)])
    return np.where(overlap_ok, s, 0.0)


def choose_threshold(score, err) -> float:
    """The highest threshold that keeps :data:`KEEP_CHOOSE` of the answers under 1 px, rounded
    down to two decimals (the value one types)."""
    s = np.sort(score[err < 1.0])
    return float(np.floor(s[int(np.floor((1 - KEEP_CHOOSE) * len(s)))] * 100) / 100)


def rule(score, err, tau) -> dict:
    good, bad = err < 1.0, err > 3.0
    return {"kept": int((score[good] >= tau).sum()), "n_good": int(good.sum()),
            "rejected": int((score[bad] < tau).sum()), "n_bad": int(bad.sum())}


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
    W, H, L, B, T, Rm = 900, 760, 90, 80, 50, 250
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
    for k, ((name, rows), col) in enumerate(zip(curves.items(), colors)):
        pts = [(X(p), Y(o)) for _, _, n, p, o in rows]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for (x, y), (_, _, n, _, _) in zip(pts, rows):
            cv2.circle(img, (x, y), int(3 + 2 * np.log10(n + 1)), col, -1, cv2.LINE_AA)
        cv2.line(img, (W - Rm + 15, T + 20 + 24 * k), (W - Rm + 40, T + 20 + 24 * k), col, 3)
        cv2.putText(img, name, (W - Rm + 48, T + 25 + 24 * k), font, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
    cv2.putText(img, "confidence score (predicted P(error < 1 px))", (L + 80, H - 25), font, 0.6, (30, 30, 30), 1,
                cv2.LINE_AA)
    cv2.putText(img, "observed share under 1 px (cross-validated scores)", (10, T - 20), font, 0.6, (30, 30, 30), 1,
                cv2.LINE_AA)
    cv2.putText(img, "dot size: answers in the bin", (W - Rm + 15, T + 130), font, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
    tmp = path + ".tmp.png"
    cv2.imwrite(tmp, img)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# cost


def cost(photos_dir: str, repeats: int = 15) -> dict:
    """Median ms of ``confidence.assess`` (mode ``fast``) on a 1024x768 pair, per kind of
    evidence (the full-resolution refinement's statistics given, or not), interleaved."""
    photos = [data._read_rgb(f) for f in data.list_images(photos_dir)]
    src, tgt, Hs, _ = pairs_of_size(photos, 1, FULLRES_SEED, (1024, 768))
    s, t = cv2.cvtColor(src[0], cv2.COLOR_RGB2GRAY), cv2.cvtColor(tgt[0], cv2.COLOR_RGB2GRAY)
    refine = {"status": "ok", "patches": 200, "inliers": 200, "inlier_fraction": 1.0, "residual_px": 0.1}
    times = {"fullres": [], "photometric": []}
    for _ in range(repeats):
        for e, ref in (("fullres", refine), ("photometric", None)):
            t0 = time.perf_counter()
            conf.assess(s, t, Hs[0], "fast", refine=ref)
            times[e].append(1000 * (time.perf_counter() - t0))
    return {"size": f"{t.shape[1]}x{t.shape[0]}", **{e: float(np.median(v)) for e, v in times.items()}}


def cpu_name() -> str:
    """The CPU's model name and the vector flags that matter here (Linux), else the machine type."""
    try:
        info = open("/proc/cpuinfo").read()
    except OSError:
        return platform.processor() or platform.machine()
    model = re.search(r"^model name\s*:\s*(.+)$", info, re.M)
    flags = set((re.search(r"^flags\s*:\s*(.+)$", info, re.M) or [None, ""])[1].split())
    have = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"{model.group(1).strip() if model else platform.machine()}, flags {' '.join(have) or 'none of avx2/avx512'}"


# ----------------------------------------------------------------------------------------------
# the report


def pct(a: int, n: int) -> str:
    return f"{100 * a / n:.1f} % of {n}" if n else "-"


def report(rows: list, args, held: list) -> tuple[list, dict, dict, float]:
    """The page's lines, the coefficients, the reliability curves and the threshold; ``held``: the
    rows of ``--check-wide`` (scored, never fitted)."""
    err = np.array([r["error"] for r in rows])
    y = (err < 1.0).astype(np.float64)
    kinds = np.array([evidence(r) for r in rows])
    X = [conf.features(inputs(r), k) for r, k in zip(rows, kinds)]
    overlap_ok = np.array([r["overlap"] >= conf.MIN_OVERLAP for r in rows])
    sets = np.array([r["set"] for r in rows])
    configs = np.array([r["config"] for r in rows])
    photos = sorted({r["photo"] for r in rows})
    order = np.random.default_rng(FOLD_SEED).permutation(len(photos))
    fold_of = {p: int(order[i]) % FOLDS for i, p in enumerate(photos)}
    fold = np.array([fold_of[r["photo"]] for r in rows])
    everything = np.ones(len(rows), bool)

    coefs = fit_all(X, kinds, y, everything)
    in_sample = score_all(coefs, X, kinds, overlap_ok)
    tau = choose_threshold(in_sample, err)
    cv, cv_tau = np.zeros(len(rows)), np.zeros(len(rows))
    for f in range(FOLDS):
        s = score_all(fit_all(X, kinds, y, fold != f), X, kinds, overlap_ok)
        cv[fold == f] = s[fold == f]
        cv_tau[fold == f] = choose_threshold(s[fold != f], err[fold != f])
    cv_kept = cv >= cv_tau  # each answer judged by a threshold chosen without its photo

    cpu = cpu_name()
    cmd = "OMP_NUM_THREADS=1 python scripts/calibrate_confidence.py --val VAL --write" + (
        f" --check-wide {held[0]['seed']}" if held else "")
    L = ["# Confidence calibration", "",
         "Regenerate this page, the diagram, the coefficients and the threshold (`OK_SCORE`) in "
         "`src/ihn_cli/confidence.py`:", "",
         f"    {cmd}", "",
         "(VAL: the validation photos; every figure below is from that run.) The score "
         "(`confidence.score` in every answer) is the estimated probability that the answer's mean corner "
         "error is under 1 px in the target's pixels, a logistic function of the answer's evidence: "
         "`fullres` when the full-resolution refinement kept its answer (its own statistics, nearly free), "
         "`photometric` otherwise (the images' agreement under the answer, measured for the score). Nothing "
         "here trains the network; the few coefficients are fitted on the pairs below.", "",
         f"{len(rows)} answers of model {args.model} on {len(photos)} photos, each pair aligned as `ihn align` "
         "does by default and by the network alone (`--passes 1 --refine none`); error = mean corner error in "
         "the target's pixels (the wide pairs: on a grid of the overlap, as `ihn compare --protocol wide` "
         "measures it).", "",
         "| set | answers of | answers | under 1 px | 1-3 px | over 3 px | fullres evidence |",
         "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for name in SETS:
        for cfg in CONFIGS:
            m = (sets == name) & (configs == cfg)
            e = err[m]
            L.append(f"| {name} | {cfg} | {m.sum()} | {(e < 1).sum()} | {((e >= 1) & (e <= 3)).sum()} | "
                     f"{(e > 3).sum()} | {(kinds[m] == 'fullres').sum()} |")
    L += ["", "## Coefficients", "",
          f"Logistic regression per kind of evidence (ridge {RIDGE}; a weight whose sign would contradict its "
          "feature is held at 0), fitted on all the answers:", "",
          "| evidence | answers (under 1 px) | intercept, weights | features |", "| --- | --- | --- | --- |"]
    for e in conf.EVIDENCE:
        m = kinds == e
        kept = "" if fittable(y[m]) else f" (fewer than {MIN_EACH} answers on one side of 1 px: not refitted, those of confidence.py kept)"
        L.append(f"| {e} | {m.sum()} ({int(y[m].sum())}) | `{tuple(round(float(v), 4) for v in coefs[e])}`{kept} | "
                 f"{', '.join(conf.FEATURES[e])} |")
    L += ["", "## The `--min-confidence` rule", "",
          f"`--min-confidence {tau:.2f}`: the highest threshold that keeps {100 * KEEP_CHOOSE:.1f} % of the "
          f"answers under 1 px, rounded down. The rule asks for >= {100 * KEEP:.0f} % of the answers under 1 px "
          f"kept and >= {100 * REJECT:.0f} % of those worse than 3 px rejected. In sample: the coefficients and "
          f"the threshold from all the answers. Cross-validated: {FOLDS} folds by photo (all the crops of a "
          "photo in one fold); each answer scored by coefficients fitted on the other folds, and judged by the "
          "threshold chosen, by the same rule, on them.", "",
          "| answers | scores | kept under 1 px | rejected over 3 px | holds |", "| --- | --- | --- | --- | --- |"]
    figures = {"tau": tau}
    for part, m in (("all", everything), ("default", configs == "default"), ("network alone", configs == "network")):
        for how, s, t in (("in sample", in_sample, np.full(len(rows), tau)), ("cross-validated", cv, cv_tau)):
            good, bad = m & (err < 1), m & (err > 3)
            kept, rej = int((s >= t)[good].sum()), int((s < t)[bad].sum())
            holds = kept >= KEEP * good.sum() and rej >= REJECT * bad.sum()
            L.append(f"| {part} | {how} | {pct(kept, good.sum())} | {pct(rej, bad.sum())} | "
                     f"{'yes' if holds else 'no'} |")
            figures[(part, how)] = (kept, int(good.sum()), rej, int(bad.sum()), holds)
    L += wide_section(rows, in_sample, cv, cv_tau, tau, held, coefs)
    L += ["", f"Log-loss of the score: {log_loss(in_sample, y):.3f} in sample, {log_loss(cv, y):.3f} cross-validated "
          f"(mean score {cv.mean():.3f}, share under 1 px {y.mean():.3f}).", "",
          "Reliability of the cross-validated scores (bin: answers, mean score, share under 1 px); the diagram: "
          "[confidence_reliability.png](confidence_reliability.png).", ""]
    curves = {"all answers": reliability(cv, y)}
    for e in conf.EVIDENCE:
        curves[f"{e} evidence"] = reliability(cv[kinds == e], y[kinds == e])
    L += [f"- {lo:.1f}-{hi:.1f}: {n}, {p:.3f}, {o:.3f}" for lo, hi, n, p, o in curves["all answers"]]
    L += ["", "Answers that the cross-validated rule got wrong (kept though worse than 3 px, or rejected though "
          "under 1 px):", ""]
    wrong = [k for k in range(len(rows)) if (err[k] > 3 and cv_kept[k]) or (err[k] < 1 and not cv_kept[k])]
    L += [f"- {rows[k]['set']}, photo {rows[k]['photo']}, {rows[k]['config']}: error {err[k]:.2f} px, "
          f"{kinds[k]} evidence, score {cv[k]:.3f} (threshold {cv_tau[k]:.2f})" for k in wrong] or ["- none"]
    L += ["", "## What other measurements would add", "",
          "Each measurement below added as one more feature (to the evidence it is measured for), "
          "cross-validated log-loss, lower is better:", ""]
    base = np.zeros(len(rows))
    for f in range(FOLDS):
        s = score_all(fit_all(X, kinds, y, fold != f, signed=False), X, kinds, overlap_ok)
        base[fold == f] = s[fold == f]
    L.append(f"- none (the score's features, fitted without the sign rule): {log_loss(base, y):.3f}")
    for name, fn in CANDIDATES.items():
        extra = [fn(r) for r in rows]
        # The feature joins the evidence for which it is measured on every answer.
        joins = {e: fittable(y[kinds == e]) and all(v is not None for v, k in zip(extra, kinds) if k == e)
                 for e in conf.EVIDENCE}
        X2 = [list(x) + [v] if joins[k] else list(x) for x, v, k in zip(X, extra, kinds)]
        s2 = np.zeros(len(rows))
        for f in range(FOLDS):
            s = score_all(fit_all(X2, kinds, y, fold != f, signed=False), X2, kinds, overlap_ok)
            s2[fold == f] = s[fold == f]
        L.append(f"- {name} (to {' and '.join(e for e, j in joins.items() if j) or 'no'} evidence): "
                 f"{log_loss(s2, y):.3f}")
    c = cost(args.val)
    L += ["", "## Cost", "",
          f"`confidence.assess` on a {c['size']} pair (`--confidence fast`, median of 15, {cpu}, one thread): "
          f"{c['fullres']:.1f} ms with `fullres` evidence, {c['photometric']:.1f} ms with `photometric` evidence "
          "(the fine-scale peak: five warps at up to 1024 px). `--confidence full` adds the backward direction "
          "to the network's batch (a second network direction per pair) and reports `fb_error_px`; it does not "
          "change the score.", ""]
    return L, coefs, curves, tau


def wide_section(rows: list, in_sample, cv, cv_tau, tau: float, held: list, coefs: dict) -> list:
    """The rule on the wide pairs alone, the default's answers and the network's: the fitted seed
    (in sample and cross-validated) and the ``--check-wide`` seed (scored by ``coefs``, judged by
    ``tau``); ``ok``: the score at least the threshold, the status ``ok``."""
    L = ["", "## The wide pairs", "",
         "The rule on the `wide` pairs alone (`ihn compare --protocol wide`, 24 pairs a seed). Seed "
         f"{WIDE_SEED} is in the fit; the other seed's pairs were never fitted on, scored by the coefficients "
         f"above and judged by `--min-confidence {tau:.2f}` (an answer at or above it is `ok`).", "",
         "| seed | answers of | scores | answers | under 1 px | over 3 px | over 3 px and ok | kept under 1 px | "
         "rejected over 3 px | holds |", "| --- | --- | --- | ---: | ---: | ---: | ---: | --- | --- | --- |"]
    parts = []
    sets = np.array([r["set"] for r in rows])
    configs = np.array([r["config"] for r in rows])
    err = np.array([r["error"] for r in rows])
    for cfg in CONFIGS:
        m = (sets == "wide") & (configs == cfg)
        parts.append((WIDE_SEED, cfg, "in sample", err[m], in_sample[m], np.full(m.sum(), tau)))
        parts.append((WIDE_SEED, cfg, "cross-validated", err[m], cv[m], cv_tau[m]))
    if held:
        e = np.array([r["error"] for r in held])
        kinds = np.array([evidence(r) for r in held])
        X = [conf.features(inputs(r), k) for r, k in zip(held, kinds)]
        s = score_all(coefs, X, kinds, np.array([r["overlap"] >= conf.MIN_OVERLAP for r in held]))
        cfgs = np.array([r["config"] for r in held])
        for cfg in CONFIGS:
            m = cfgs == cfg
            parts.append((held[0]["seed"], cfg, "held out", e[m], s[m], np.full(m.sum(), tau)))
    for seed, cfg, how, e, s, t in parts:
        good, bad = e < 1, e > 3
        kept, rej = int((s >= t)[good].sum()), int((s < t)[bad].sum())
        holds = kept >= KEEP * good.sum() and rej >= REJECT * bad.sum()
        L.append(f"| {seed} | {cfg} | {how} | {len(e)} | {good.sum()} | {bad.sum()} | {bad.sum() - rej} | "
                 f"{pct(kept, good.sum())} | {pct(rej, bad.sum())} | {'yes' if holds else 'no'} |")
    return L


def write_coefficients(coefs: dict, tau: float) -> None:
    """``CALIBRATION = {...}`` and ``OK_SCORE = ...`` in src/ihn_cli/confidence.py replaced by
    ``coefs`` and ``tau``."""
    text = open(CONF_PY).read()
    body = "CALIBRATION = {\n" + "".join(f'    "{e}": {tuple(round(float(v), 4) for v in coefs[e])},\n'
                                         for e in conf.EVIDENCE) + "}"
    new, n = re.subn(r"CALIBRATION = \{\n(?:    .*\n)*\}", body, text)
    new, n_ok = re.subn(r"^OK_SCORE = .*$", f"OK_SCORE = {tau:.2f}", new, flags=re.M)
    if n != 1 or n_ok != 1:
        raise SystemExit("CALIBRATION or OK_SCORE not found in " + CONF_PY)
    with open(CONF_PY + ".tmp", "w") as f:
        f.write(new)
    os.replace(CONF_PY + ".tmp", CONF_PY)


def cached(path: str | None, make_pairs, model: str) -> list[dict]:
    """The measurements of the pairs ``make_pairs()``, read from ``path`` when it exists, else
    measured (and written there, when a path is given)."""
    if path and os.path.exists(path):
        return [json.loads(line) for line in open(path)]
    aligner = Aligner.from_pretrained(model)
    with open(path + ".part" if path else os.devnull, "w") as f:
        rows = measure(aligner, make_pairs(), f)
    if path:
        os.replace(path + ".part", path)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--val", required=True)
    ap.add_argument("--model", default="ihn-1s")
    ap.add_argument("--cache", default=None, help="measurements as JSON lines (read when it exists, else written)")
    ap.add_argument("--check-wide", type=int, default=None, metavar="SEED",
                    help="also score 24 wide pairs of this seed, never fitted on")
    ap.add_argument("--write", action="store_true", help="write the coefficients, docs/confidence.md and the diagram")
    args = ap.parse_args()
    rows = cached(args.cache, lambda: all_pairs(args.val), args.model)
    held = []
    if args.check_wide is not None:
        photos = [data._read_rgb(f) for f in data.list_images(args.val)]
        held = cached(args.cache and f"{args.cache}.wide{args.check_wide}",
                      lambda: wide_set(photos, WIDE_PAIRS, args.check_wide), args.model)
        held = [{**r, "seed": args.check_wide} for r in held]
    lines, coefs, curves, tau = report(rows, args, held)
    print("\n".join(lines))
    print("CALIBRATION = {" + ", ".join(f'"{e}": {tuple(round(float(v), 4) for v in b)}' for e, b in coefs.items())
          + "}")
    if args.write:
        write_coefficients(coefs, tau)
        with open(DOC + ".tmp", "w") as f:
            f.write("\n".join(lines) + "\n")
        os.replace(DOC + ".tmp", DOC)
        draw_reliability(PLOT, curves)


if __name__ == "__main__":
    main()
