"""Link and chain errors of `ihn align --sequence` tracks and of SIFT baselines, against make_sequence.py's truth.

    python scripts/sequence_error.py SEQ_DIR [TRACK.ndjson ...] [--baselines sift,magsac,sift-direct] [--json]
                                     [--per-frame]

(SEQ_DIR is whichever argument is a folder; the tracks are the others.)

Errors are ``evaluate.corner_errors``: the mean distance of the four frame corners, in the
frame's own pixels (the frames all have one size), of

* each link, ``H_to_previous`` (frame k -> frame k-1) against ``truth.json``'s ``prev_H_frame``:
  mean / median / max over the links;
* the chain, ``H_to_reference`` (frame k -> the reference frame) against the truth: its error at
  the last frame ("drift", after ``frames - 1`` links with reference ``first``) and its mean / max
  over the frames.

Baselines run on the same frames: ``sift`` (SIFT+RANSAC, ``evaluate.sift_ransac``) and ``magsac``
(SIFT+MAGSAC++) link consecutive frames and chain the links as ``ihn align --sequence`` does
(a failed link is the identity); ``sift-direct`` aligns every frame to the first one directly with
SIFT+RANSAC (its links are the ones implied, ``inv(ref_H_{k-1}) @ ref_H_k``).

``--per-frame`` adds, for each track, one line per frame: its link's and its chain's error, how
it was placed (``anchor``, ``anchor_status``) and its link's ``refine_status``, to find the bad ones.
"""
import argparse
import json
import os
import sys

import numpy as np

from ihn_cli import geometry as geo
from ihn_cli.evaluate import corner_errors, sift_magsac, sift_ransac
from ihn_cli.sequence import chain_to_reference, read_frames


def stats(e) -> dict:
    e = np.asarray(e, np.float64)
    return {"mean": float(e.mean()), "median": float(np.median(e)), "max": float(e.max())}


def score(name, frames_idx, prev_H, ref_H, ref_index, truth, wh) -> dict:
    """Errors of one method: ``prev_H[j]`` / ``ref_H[j]`` for the frames ``frames_idx[j]`` (prev_H[0] unused)."""
    gt_prev = truth["prev_H_frame"]
    gt0 = ([np.asarray(H, np.float64) for H in truth["ref_H_frame"]] if "ref_H_frame" in truth
           else chain_to_reference([np.eye(3) if H is None else np.asarray(H) for H in gt_prev], 0))  # k -> 0
    gt_ref = [geo.compose(geo.invert(gt0[ref_index]), gt0[k]) for k in frames_idx]  # frame k -> the reference
    link_gt = [geo.compose(geo.invert(gt0[frames_idx[j - 1]]), gt0[frames_idx[j]]) for j in range(1, len(frames_idx))]
    if all(frames_idx[j] == frames_idx[j - 1] + 1 for j in range(1, len(frames_idx))):
        link_gt = [gt_prev[k] for k in frames_idx[1:]]
    links = corner_errors(prev_H[1:], link_gt, wh)
    chain = corner_errors(ref_H, gt_ref, wh)
    return {"method": name, "links": len(links), "link": stats(links), "drift": float(chain[-1]),
            "chain": stats(chain), "link_errors": [float(e) for e in links], "chain_errors": [float(e) for e in chain]}


def track_result(path, truth, wh) -> dict:
    recs = [json.loads(line) for line in open(path) if line.strip()]
    idx = [r["frame"] for r in recs]
    prev_H = [np.eye(3) if r["H_to_previous"] is None else np.asarray(r["H_to_previous"]) for r in recs]
    ref_H = [np.asarray(r["H_to_reference"]) for r in recs]
    ref = next(k for k, r in enumerate(recs) if r["frame"] == r["reference"])
    res = score(path, idx, prev_H, ref_H, recs[0]["reference"], truth, wh)
    anchors = [r.get("anchor") for k, r in enumerate(recs) if k != ref]
    res["anchors"] = {a: anchors.count(a) for a in sorted(set(anchors), key=str)}
    res["frames"] = [{"frame": r["frame"], "link": None if e_link is None else float(e_link), "chain": float(e_chain),
                      "anchor": r.get("anchor"), "anchor_status": r.get("anchor_status"),
                      "refine_status": r.get("refine_status")}
                     for r, e_link, e_chain in zip(recs, [None] + res.pop("link_errors"), res.pop("chain_errors"))]
    # The same links, chained only (what --anchor chain gives).
    chained = score(path + " (its links chained)", idx, prev_H, chain_to_reference(prev_H, ref), recs[0]["reference"],
                    truth, wh)
    return [res, chained]


def baseline_result(kind, frames, truth, wh) -> dict:
    fit = {"sift": sift_ransac, "magsac": sift_magsac, "sift-direct": sift_ransac}[kind]
    imgs = [f.image for f in frames]
    idx = [f.index for f in frames]
    eye = lambda H: np.eye(3) if H is None else H  # noqa: E731
    if kind == "sift-direct":
        ref_H = [np.eye(3)] + [eye(fit(imgs[k], imgs[0])) for k in range(1, len(imgs))]
        prev_H = [np.eye(3)] + [geo.compose(geo.invert(ref_H[k - 1]), ref_H[k]) for k in range(1, len(imgs))]
        name = "SIFT+RANSAC to the first frame"
    else:
        prev_H = [np.eye(3)] + [eye(fit(imgs[k], imgs[k - 1])) for k in range(1, len(imgs))]
        ref_H = chain_to_reference(prev_H, 0)
        name = {"sift": "SIFT+RANSAC, chained", "magsac": "SIFT+MAGSAC++, chained"}[kind]
    return score(name, idx, prev_H, ref_H, idx[0], truth, wh)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("paths", nargs="+", metavar="SEQ_DIR|TRACK")
    ap.add_argument("--baselines", default="", help="comma-separated: sift, magsac, sift-direct")
    ap.add_argument("--json", action="store_true", help="one JSON line per method instead of the table")
    ap.add_argument("--per-frame", action="store_true", help="each track's errors frame by frame, after the table")
    args = ap.parse_args()
    dirs = [p for p in args.paths if os.path.isdir(p)]
    if len(dirs) != 1:
        ap.error("give exactly one SEQ_DIR (a folder with truth.json)")
    args.seq, args.tracks = dirs[0], [p for p in args.paths if p != dirs[0]]
    truth = json.load(open(f"{args.seq}/truth.json"))
    wh = tuple(truth["size"]) if "size" in truth else next(iter(read_frames(args.seq))).image.shape[1::-1]
    results = [r for t in args.tracks for r in track_result(t, truth, wh)]
    kinds = [k for k in args.baselines.split(",") if k]
    if kinds:
        frames = list(read_frames(args.seq))
        results += [baseline_result(k, frames, truth, wh) for k in kinds]
    for r in results:
        if "frames" not in r:  # the per-frame lists of the tracks only
            r.pop("link_errors"), r.pop("chain_errors")
    if args.json:
        for r in results:
            print(json.dumps(r))
        return
    print(f"{args.seq}: {truth.get('camera', '?')} camera, {len(truth['prev_H_frame'])} frames {wh[0]}x{wh[1]}; "
          "corner error, frame px")
    print("| method | links | per-link mean / median / max | drift at the last frame | chain mean / max | anchors |")
    print("| --- | ---: | --- | ---: | --- | --- |")
    for r in results:
        li, ch = r["link"], r["chain"]
        anchors = ", ".join(f"{k} {v}" for k, v in r.get("anchors", {}).items())
        print(f"| {r['method']} | {r['links']} | {li['mean']:.4f} / {li['median']:.4f} / {li['max']:.4f} | "
              f"{r['drift']:.4f} | {ch['mean']:.4f} / {ch['max']:.4f} | {anchors} |")
    if args.per_frame:
        for r in results:
            if "frames" in r:
                print(f"\n{r['method']}: frame, link error, chain error (px), anchor, anchor_status, refine_status")
                for f in r["frames"]:
                    link = "-" if f["link"] is None else f"{f['link']:.4f}"
                    print(f"{f['frame']:6d} {link:>7s} {f['chain']:7.4f}  {f['anchor']} {f['anchor_status']} "
                          f"{f['refine_status']}")


if __name__ == "__main__":
    sys.exit(main())
