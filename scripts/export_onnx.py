"""Export the shipped models as ONNX graphs into weights/ and link each in the registry to its weights.

    python scripts/export_onnx.py [NAME ...]      # default: every trained model

Each ``weights/NAME.onnx`` is ``ihn export NAME`` (the model's own iterations); the registry entry's
``onnx`` object records its file, sha256 and the sha256 of the weights file it came from
(``weights.resolve_onnx`` ignores a graph whose source is not the entry's current weights).
tests/test_onnx_shipped.py checks every shipped graph still gives the weights' answers.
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
        W.register_onnx(name, file=file, sha256=sha, source_sha256=info["sha256"], iters=int(meta["ihn_iters"]))
        print(f"{name}: weights/{file} sha256 {sha[:12]}... from {info['sha256'][:12]}... "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
