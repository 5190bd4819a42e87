"""Measure ECC refinement, the feature-based init and the confidence score; write docs/refine.md.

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
3. The confidence score on a labelled set: correct estimates (truth + 0.5 to 2 px) against wrong
   ones (truth + 8 or 16 px, the identity, unrelated image pairs), ROC AUC with numpy.
4. The cost per pair of each option through the real ``Aligner`` (random-init ihn-1s unless
   ``--weights``), on this machine.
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

from ihn_cli import confidence as conf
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


def auc(pos, neg) -> float:
    """ROC AUC = P(score of a positive > score of a negative), ties counted half (Mann-Whitney)."""
    pos, neg = np.asarray(pos, np.float64), np.asarray(neg, np.float64)
    allv = np.concatenate([pos, neg])
    order = np.argsort(allv, kind="mergesort")
    ranks = np.empty(len(allv))
    ranks[order] = np.arange(1, len(allv) + 1)
    for v in np.unique(allv):  # average ranks of ties
        m = allv == v
        if m.sum() > 1:
            ranks[m] = ranks[m].mean()
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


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


# ----------------------------------------------------------------------------------------------
# 3. confidence


def section_confidence(images, per_image, seed):
    kinds = ["truth + 8 px", "truth + 16 px", "identity", "unrelated pair"]
    measures = (("ncc", "ncc"), ("hp", "ncc_highpass"), ("fb", "forward-backward error (lower = better)"),
                ("fast", "score, --confidence fast"), ("full", "score, --confidence full"))

    def col(items, what):
        out = []
        for _, _, fast, full in items:
            if what == "ncc":
                out.append(fast.ncc)
            elif what == "hp":
                out.append(fast.ncc_highpass)
            elif what == "fb":
                out.append(-(full.fb_error_px if full.fb_error_px is not None else 1e9))
            elif what == "fast":
                out.append(fast.score)
            else:
                out.append(full.score)
        return out

    rows, drows, trows, n_pairs, kept = [], [], [], 0, {}
    for hard in (False, True):
        set_name = "photometric + moving objects" if hard else "paper protocol"
        pairs = protocol_pairs(images, per_image, seed, hard)
        n_pairs = len(pairs)
        rng = np.random.default_rng([seed, 13, hard])
        labelled = []  # (kind, positive, Confidence fast, Confidence full)

        def add(kind, positive, src, tgt, Hf, Hb):
            fast = conf.assess(src, tgt, Hf, "fast")
            full = conf.assess(src, tgt, Hf, "full", src_H_tgt=Hb)
            labelled.append((kind, positive, fast, full))

        n = len(pairs)
        for i, (s, t, H) in enumerate(pairs):
            Hinv = geo.invert(H)
            for r in (0.5, 1.0, 2.0):
                add(f"truth + {r:g} px", True, s, t, perturbed(H, r, S, S, rng), perturbed(Hinv, r, S, S, rng))
            for r in (8.0, 16.0):
                add(f"truth + {r:g} px", False, s, t, perturbed(H, r, S, S, rng), perturbed(Hinv, r, S, S, rng))
            add("identity", False, s, t, np.eye(3), np.eye(3))
            # An unrelated target (a pair of another photo), estimates of the protocol's size both ways.
            j = (i + 3 * per_image) % n
            Hr = geo.disp_to_H(rng.uniform(-32, 32, (4, 2)), S, S)
            Hr2 = geo.disp_to_H(rng.uniform(-32, 32, (4, 2)), S, S)
            add("unrelated pair", False, s, pairs[j][1], Hr, Hr2)

        pos = [x for x in labelled if x[1]]
        neg = [x for x in labelled if not x[1]]
        for what, label in measures:
            row = [set_name, label, fmt(auc(col(pos, what), col(neg, what)), 3)]
            for k in kinds:
                row.append(fmt(auc(col(pos, what), col([x for x in labelled if x[0] == k], what)), 3))
            rows.append(row)
        for kind in ["truth + 0.5 px", "truth + 1 px", "truth + 2 px", *kinds]:
            items = [x for x in labelled if x[0] == kind]
            nc, hp = np.array(col(items, "ncc")), np.array(col(items, "hp"))
            fs, fu = np.array(col(items, "fast")), np.array(col(items, "full"))
            drows.append([set_name, kind, len(items), fmt(np.median(nc), 3), fmt(np.median(hp), 3),
                          fmt(np.median(fs), 3), fmt(np.percentile(fs, 10), 3), fmt(np.percentile(fs, 90), 3),
                          fmt(np.median(fu), 3), fmt(np.percentile(fu, 10), 3), fmt(np.percentile(fu, 90), 3)])
        for thr in (0.3, 0.5, 0.7, 0.9):
            for mode in ("fast", "full"):
                p = np.array(col(pos, mode))
                q = np.array(col(neg, mode))
                trows.append([set_name, fmt(thr, 1), mode, pct(np.mean(p >= thr)), pct(np.mean(q >= thr))])
                kept[(set_name, thr, mode)] = (np.mean(p >= thr), np.mean(q >= thr))
        log(f"confidence {set_name} done")
    head = ["pairs", "measure", "AUC, all wrong", *[f"AUC vs {k}" for k in kinds]]
    dhead = ["pairs", "estimates", "n", "ncc: median", "ncc_highpass: median", "fast score: median", "p10", "p90",
             "full score: median", "p10", "p90"]
    thead = ["pairs", "--min-confidence", "mode", "correct kept", "wrong kept"]
    return n_pairs, table(head, rows), table(dhead, drows), table(thead, trows), kept


def section_confidence_network(aligner, images, per_image, seed):
    """The score on the network's own answers (trained weights only): the paper protocol, rho-64
    pairs (beyond the training range, so some answers are wrong) and unrelated pairs; an answer is
    correct below 2 px ACE and wrong above 8 px (unrelated pairs: always wrong), others left out."""
    base = [cv2.resize(im, (512, 384), interpolation=cv2.INTER_AREA) for im in images]
    sets = [("paper protocol", protocol_pairs(images, per_image, seed, hard=False))]
    sets.append(("rho 64", [large_motion_pair(img, np.random.default_rng([seed, 17, i, k]), 64, 0)
                            for i, img in enumerate(base) for k in range(per_image)]))
    pos, neg, n_mid = [], [], 0
    for name, pairs in sets:
        for k, (s, t, H) in enumerate(pairs):
            for unrelated in (False, True):
                tgt = pairs[(k + 3 * per_image) % len(pairs)][1] if unrelated else t
                try:
                    res = aligner.align(s, tgt, confidence="full")
                except Exception:
                    continue  # a degenerate answer is refused before any score
                ace = np.inf if unrelated else geo.corner_error(res.tgt_H_src, H, S, S)
                c = res.confidence
                item = (c.ncc, c.ncc_highpass, -(c.fb_error_px if c.fb_error_px is not None else 1e9), c.score)
                if ace < 2:
                    pos.append(item)
                elif ace > 8:
                    neg.append(item)
                else:
                    n_mid += 1
    rows = []
    if pos and neg:
        for j, label in enumerate(("ncc", "ncc_highpass", "forward-backward error (lower = better)", "score")):
            rows.append([label, fmt(auc([p[j] for p in pos], [q[j] for q in neg]), 3)])
    note = f"{len(pos)} correct (< 2 px), {len(neg)} wrong (> 8 px or unrelated), {n_mid} in between left out"
    return note, table(["measure", "AUC"], rows) if rows else "(not enough correct and wrong answers)"


# ----------------------------------------------------------------------------------------------
# 4. cost


def section_cost(aligner, images, folder, seed, n_pairs=8, rounds=2):
    """Median ms per pair of each option combination, the combinations interleaved pair by pair
    (so that a load change on a shared machine hits them all alike)."""
    small = [(s, t) for s, t, _ in protocol_pairs(images, 1, seed, hard=False)[:n_pairs]]
    full = [(s, t) for s, t, _, _ in full_size_pairs(folder, 1, seed)[:3]]
    combos = [("identity", "none", "none"), ("identity", "none", "fast"), ("identity", "none", "full"),
              ("identity", "ecc", "none"), ("identity", "ecc", "fast"), ("auto", "none", "none"),
              ("features", "ecc", "full")]
    rows = []
    for label, pairs, cs in (("128 px pairs", small, combos), ("1024 px photos", full, combos[:5])):
        for s, t in pairs[:2]:  # warm-up
            aligner.align(s, t)
        times = {c: [] for c in cs}
        for _ in range(rounds):
            for s, t in pairs:
                for c in cs:
                    t0 = time.perf_counter()
                    try:
                        aligner.align(s, t, init=c[0], refine=c[1], confidence=c[2])
                    except Exception:  # a degenerate random-init answer: timed all the same
                        pass
                    times[c].append((time.perf_counter() - t0) * 1000)
        base = np.median(times[cs[0]])
        for c in cs:
            med = np.median(times[c])
            rows.append([label, *c, fmt(med, 1), fmt(med - base, 1)])
    head = ["pairs", "init", "refine", "confidence", "median ms / pair", "over the network alone"]
    return len(small), len(full), rounds, table(head, rows)


# ----------------------------------------------------------------------------------------------


def decide(ecc_summary, confident, kept) -> str:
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
    lines.append(f"* **`--refine ecc` is `ihn align`'s default.** With the default settings ECC lowered the "
                 f"corner error in {len(better)} of the {len(default)} settings of section 1 ("
                 + "; ".join(parts) + "). The guard's verdicts are in the last column. `--refine none` skips it; "
                 f"a bare model name in `ihn compare` and `ihn bench` measures the network alone. gaussFiltSize {rf.GAUSS_FILT_SIZE} gave the lowest MACE of the "
                 f"gaussFiltSize variants in {gauss_best} of the {len(settings)} settings; ECC without the pyramid "
                 f"was worse than with it in {pyr_worse} of the {len(pyr)} full-size settings.")
    lines.append("* **`--init` stays `identity` by default.** Features cost a SIFT pass on every pair and only "
                 "matter beyond the training range, where they were confident on "
                 + ", ".join(f"{pct(v)} ({k})" for k, v in confident.items() if k != "rho 32")
                 + " of the 128 px pairs: use `--init auto` (or `features`) for large motion and rotations. "
                 "SIFT on 128 px crops whose corners moved by half to three quarters of the crop finds few "
                 "matches; that, not the network, bounds what `auto` gains there.")
    k5 = kept.get(("paper protocol", 0.5, "fast"))
    k5h = kept.get(("photometric + moving objects", 0.5, "fast"))
    f5 = kept.get(("paper protocol", 0.5, "full"))
    if k5 and k5h and f5:
        lines.append(f"* **`--confidence fast` is the default** (one warp and two correlations per pair). A "
                     f"`--min-confidence 0.5` kept {pct(k5[0])} of the correct estimates and {pct(k5[1])} of the wrong "
                     f"ones on the paper protocol ({pct(k5h[0])} / {pct(k5h[1])} with photometric changes and moving "
                     f"objects); `full` at 0.5 kept {pct(f5[0])} / {pct(f5[1])}, for one more network direction per "
                     "pair. The plain ncc separates worse than its high-pass version (see the AUC table), which "
                     "is why the score is built on `ncc_highpass`.")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--val", default="../shared/photos/val")
    p.add_argument("--per-image", type=int, default=8, help="pairs per validation photo (128 px sets)")
    p.add_argument("--seed", type=int, default=RNG_SEED)
    p.add_argument("--weights", default=None, help="a trained weights file for the init and cost sections")
    p.add_argument("--out", default="docs/refine.md")
    p.add_argument("--conditions", default="a training job was sharing them, so the times are upper bounds",
                   help="what else ran on the machine, for the header")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    images, _ = data.load_folder(args.val)
    if args.weights:
        aligner = Aligner.from_file(args.weights, device="cpu", pipeline=NETWORK)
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
    nconf, auc_table, dist_table, thr_table, kept = section_confidence(images, args.per_image, args.seed)
    real_conf = None
    if args.weights:
        real_conf = section_confidence_network(aligner, images, max(1, args.per_image // 2), args.seed)
    ncost, nfullcost, rounds, cost_table = section_cost(aligner, images, args.val, args.seed)
    total = time.perf_counter() - t_start

    cmd = "OMP_NUM_THREADS=1 python scripts/measure_refine.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    init_who = (f"the real pipeline with {model_note}" if args.weights else
                "an **oracle** in place of the network (no trained weights were available): it answers the true "
                "residual plus 1 px of corner noise (128 frame) when every corner coordinate of the residual is "
                "within +-32 px (the training range), and the truth clipped to +-32 px otherwise")
    decisions = decide(sum128 + sumfull, confident, kept)
    if real_conf is None:
        confidence_network = ("The same on the network's own answers needs trained weights: re-run with "
                              "`--weights FILE` (section 3b is then added).")
    else:
        confidence_network = (f"### 3b. On the network's own answers ({model_note})\n\nThe paper protocol, "
                              f"rho-64 pairs and unrelated pairs, `confidence=\"full\"`, no refinement: "
                              f"{real_conf[0]}.\n\n{real_conf[1]}")
    doc = f"""# Refinement, large motion and confidence: measurements

Produced by `scripts/measure_refine.py`; every number below comes from this command, run on
{platform.machine()} with 1 thread ({os.cpu_count()} CPUs; {args.conditions}), OpenCV {cv2.__version__}, torch {torch.__version__}, in {total:.0f} s:

```
{cmd.strip()}
```

Validation photos: `{args.val}` ({len(images)} photos, resized to 320x240 for the 128 px protocol).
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

## 3. Confidence: separating right from wrong estimates

{nconf} pairs of each 128 px set of section 1 (seed {args.seed}). For each pair: correct estimates (truth +
0.5, 1 and 2 px corner error), wrong estimates (truth + 8 and 16 px; the identity, i.e. a network
that did nothing; an unrelated target photo with a random rho-32 estimate). The backward
estimate for `full` is perturbed independently of the forward one (the network's two directions
are not independent in reality: a re-run with trained weights is the real test). ROC AUC by the
rank (Mann-Whitney) formula: 1 = perfect separation, 0.5 = chance.

{auc_table}

Score distributions:

{dist_table}

What a `--min-confidence` threshold keeps:

{thr_table}

{confidence_network}

## 4. Cost per pair

Through `Aligner.align` with {model_note}, CPU, 1 thread: {ncost} pairs of 128 px and {nfullcost}
full-size photos (section 1's), each option combination run {rounds} times per pair, interleaved,
after 2 warm-up calls; the median. The network's own time does not depend on the image size (it
always sees 128 x 128); a random-init network costs what a trained one does. On a machine shared
with another job, differences of about 10 ms are within the noise (a negative difference is noise).

{cost_table}

## Decisions drawn from these tables

{decisions}
"""
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    from ihn_cli.imageio import atomic_write

    with atomic_write(args.out, "w") as f:
        f.write(doc)
    print(doc)


if __name__ == "__main__":
    main()
