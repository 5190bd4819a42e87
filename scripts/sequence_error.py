"""Error of each link of `ihn align --sequence` against make_sequence.py's truth.

    python scripts/sequence_error.py TRACK.ndjson [SEQ_DIR] [--size 640x480]

Mean corner error (frame px, the four frame corners) of every `H_to_previous` against
`SEQ_DIR/truth.json`'s `prev_H_frame`.
"""
import argparse
import json

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("track")
ap.add_argument("seq", nargs="?", default="/tmp/seq")
ap.add_argument("--size", default="640x480")
args = ap.parse_args()
w, h = (int(v) for v in args.size.split("x"))
truth = json.load(open(f"{args.seq}/truth.json"))["prev_H_frame"]
C = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T
errs = []
for line in open(args.track):
    d = json.loads(line)
    if d["H_to_previous"] is None:
        continue
    pa, pt = np.array(d["H_to_previous"]) @ C, np.array(truth[d["frame"]]) @ C
    errs.append(np.linalg.norm(pa[:2] / pa[2] - pt[:2] / pt[2], axis=0).mean())
e = np.array(errs)
print(f"{len(e)} links, MACE {e.mean():.3f}, {100 * (e < 1).mean():.0f} % < 1 px")
