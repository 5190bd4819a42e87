"""Export the shipped models again as the graphs in weights/ (after a change to the exporter).

    python scripts/export_onnx.py [NAME ...]      # default: every trained model

Each ``weights/NAME.onnx`` is ``ihn export NAME`` (the model's own iterations) written over the
graph it was loaded from: the graph carries the weights, so it stays the model's weights file
(``file``, ``sha256``) and its ``onnx`` graph, both recorded anew. An int8 graph made from the old
file is then stale (not used) until it is made again. tests/test_engine.py checks that every
shipped graph gives the torch engine's answers.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from ihn_cli import weights as W  # noqa: E402
from ihn_cli.export import export_onnx  # noqa: E402


def main() -> None:
    names = sys.argv[1:] or [n for n, e in W.list_models().items() if e.get("file")]
    for name in names:
        t0 = time.perf_counter()
        model, info = W.load_named(name)
        file = f"{name}.onnx"
        meta = export_onnx(model, info["config"], W.weights_dir() / file, name=name, source_sha256=info["sha256"])
        sha = W.sha256_file(W.weights_dir() / file)
        W.register(name, file=file, sha256=sha, config=info["config"])
        W.register_onnx(name, file=file, sha256=sha, source_sha256=sha, iters=int(meta["ihn_iters"]))
        print(f"{name}: weights/{file} sha256 {sha[:12]}... from {info['sha256'][:12]}... "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
