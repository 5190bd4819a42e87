"""Error of each link of `ihn align --sequence` against make_sequence.py's truth.

    python scripts/sequence_error.py TRACK.ndjson SEQ_DIR

Corner error (``evaluate.corner_errors``: frame px, the four frame corners) of every
`H_to_previous` against `SEQ_DIR/truth.json`'s `prev_H_frame`, at the frame size the track reports.
"""
import argparse
import json

import numpy as np

from ihn_cli.evaluate import corner_errors

ap = argparse.ArgumentParser()
ap.add_argument("track")
ap.add_argument("seq")
args = ap.parse_args()
truth = json.load(open(f"{args.seq}/truth.json"))["prev_H_frame"]
links = [d for d in map(json.loads, open(args.track)) if d["H_to_previous"] is not None]
e = corner_errors([d["H_to_previous"] for d in links], [truth[d["frame"]] for d in links], [d["size"] for d in links])
print(f"{len(e)} links, MACE {e.mean():.3f}, {100 * (e < 1).mean():.0f} % < 1 px")
