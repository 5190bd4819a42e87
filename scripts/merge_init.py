"""Build a starting point for ``ihn train --init-weights`` out of several weights files.

    python scripts/merge_init.py OUT --model ihn-mov-2s --take weights/ihn-mov-1s.onnx \
        --take weights/ihn-2s.onnx:encoder.proj_h.,est2. --rename est2.gma.units.0.0.=est2.gma.local.

The model is built from the preset; each ``--take FILE[:PREFIX,PREFIX...]`` then copies the tensors
of FILE whose names (and shapes) match, only those under the prefixes when given, later ones
overriding earlier ones; the rest keeps its random initialisation (``--seed``). ``--rename
FROM=TO`` first renames the source tensors under FROM (e.g. ihn-2s's first aggregator unit, a
164->80 convolution and its norm, becomes ihn-mov-2s's local-motion block of the same shapes).
Prints what came from where. ``ihn train --init-weights`` takes every tensor of OUT whose shape matches, so this is how a
model starts from two different parents (e.g. ihn-mov-2s: the moving-object encoder and 1/4 scale
of ihn-mov-1s with the 1/2-scale projection and aggregator of ihn-2s).
"""

from __future__ import annotations

import argparse
import sys

import torch

from ihn_cli.model import PRESETS, build_model
from ihn_cli.weights import load_weights, save_weights, sha256_file

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("out")
ap.add_argument("--model", required=True, choices=sorted(PRESETS))
ap.add_argument("--take", action="append", required=True, metavar="FILE[:PREFIXES]")
ap.add_argument("--rename", action="append", default=[], metavar="FROM=TO")
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()

torch.manual_seed(args.seed)
config = dict(PRESETS[args.model])
model = build_model(config)
own = model.state_dict()
renames = [r.partition("=")[::2] for r in args.rename]  # (FROM, TO) pairs
taken_keys, sources = set(), []
for spec in args.take:
    path, _, prefixes = spec.partition(":")
    prefixes = tuple(p for p in prefixes.split(",") if p) or ("",)
    src, _ = load_weights(path)
    named = {}
    for k, v in src.state_dict().items():
        for old, new in renames:
            if k.startswith(old):
                k = new + k[len(old):]
        named[k] = v
    taken = {k: v for k, v in named.items() if k in own and own[k].shape == v.shape and k.startswith(prefixes)}
    own.update(taken)
    taken_keys |= taken.keys()
    sources.append({"file": path, "sha256": sha256_file(path), "prefixes": list(prefixes), "tensors": len(taken)})
    print(f"{path}: {len(taken)} tensors", file=sys.stderr)
model.load_state_dict(own)
left = sorted(own.keys() - taken_keys)
print(f"random init: {len(left)} tensors: {', '.join(left)}", file=sys.stderr)
meta = {"merged_from": sources, "renamed": args.rename, "random": left, "seed": args.seed}
sha = save_weights(args.out, model, config, args.model, meta)
print(f"wrote {args.out} (sha256 {sha[:12]}...)", file=sys.stderr)
