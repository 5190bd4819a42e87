"""Ship a trained weights file: export it as weights/NAME.onnx (the graph carries the weights) and
record it in the registry.

    python scripts/ship_weights.py RUN_FILE NAME --command "ihn train ..." [--append] \
        [--accuracy KEY=VALUE ...]

RUN_FILE is what ``ihn train`` exported (e.g. runs/ihn-2s/ihn-2s.pt); its provenance (the file's
``meta``) becomes a new training stage. ``--append`` adds the stage to the registry entry's earlier
stages (a run that continued the shipped weights with --init); otherwise the entry starts over.
Accuracy values are parsed as JSON where they can be (numbers), else kept as strings. The graph is
both the model's weights file and its ``onnx`` graph; an int8 graph made from older weights is
stale (not used) until it is made again (``ihn export NAME --precision int8``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from ihn_cli import weights as W  # noqa: E402
from ihn_cli.export import export_onnx  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_file")
    ap.add_argument("name")
    ap.add_argument("--command", action="append", required=True, help="The command(s) that trained this stage.")
    ap.add_argument("--append", action="store_true", help="Continue the entry's earlier stages.")
    ap.add_argument("--accuracy", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--description", default=None)
    args = ap.parse_args()

    model, info = W.load_weights(args.run_file)  # verifies the file loads (no code executed)
    stage = dict(info["meta"])
    dest = ROOT / "weights" / f"{args.name}.onnx"
    meta = export_onnx(model, info["config"], dest, name=args.name, source_sha256=info["sha256"])
    sha = W.sha256_file(dest)

    old = W.read_registry()["models"].get(args.name, {})
    prov = old.get("provenance", {}) if args.append else {}
    stages = list(prov.get("stages", [])) + [stage]
    provenance = {
        "stages": stages,
        "steps_total": sum(s["steps"] for s in stages),
        "pairs_seen_total": sum(s["pairs_seen"] for s in stages),
        "train_seconds_total": sum(s["train_seconds"] for s in stages),
        "commands": list(prov.get("commands", [])) + args.command,
    }
    accuracy = {}
    for item in args.accuracy:
        key, _, value = item.partition("=")
        try:
            accuracy[key] = json.loads(value)
        except json.JSONDecodeError:
            accuracy[key] = value
    W.register(args.name, file=dest.name, sha256=sha, config=info["config"], provenance=provenance,
               accuracy=accuracy or None, description=args.description)
    entry = W.register_onnx(args.name, file=dest.name, sha256=sha, source_sha256=sha, iters=int(meta["ihn_iters"]))
    print(json.dumps({"name": args.name, "file": str(dest.relative_to(ROOT)), "sha256": sha,
                      "steps_total": provenance["steps_total"]}, indent=1))
    assert entry["sha256"] == sha


if __name__ == "__main__":
    main()
