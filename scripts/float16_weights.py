"""Store the shipped graphs' weights as float16 in place (``graphweights.store_float16``, the step
``ihn export`` ends with), without exporting them again from torch.

    python scripts/float16_weights.py [NAME ...]      # default: every trained model

Each ``weights/NAME.onnx`` keeps its graph and metadata; its weights become float16 followed by a
Cast to float32, ``ihn_tensors_sha256`` the checksum of the weights it now holds. The registry
records the file's new sha256 (``file``, ``onnx``). An int8 graph quantized from this model's
float32 weights stays this model's int8 graph (its ``source_sha256`` follows the file; its
``fp32_onnx_sha256`` still names the float32 graph it was made from). A graph already stored so
is left as it is.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

import onnx  # noqa: E402

from ihn_cli import weights as W  # noqa: E402
from ihn_cli.atomic import write_bytes  # noqa: E402
from ihn_cli.graphweights import store_float16  # noqa: E402


def main() -> None:
    names = sys.argv[1:] or [n for n, e in W.list_models().items() if e.get("file")]
    for name in names:
        path, entry = W.resolve(name)
        model, _ = W.load_named(name)  # checks the file against the registry, and its tensors
        proto = onnx.load(str(path))
        before = path.stat().st_size
        store_float16(proto, model.state_dict())
        write_bytes(path, proto.SerializeToString())
        sha = W.sha256_file(path)
        W.load_weights(path, expected_sha256=sha)  # reads back, checksum of the stored tensors included
        W.register(name, file=entry["file"], sha256=sha, config=entry["config"])
        W.register_onnx(name, file=entry["onnx"]["file"], sha256=sha, source_sha256=sha,
                        iters=int(entry["onnx"]["iters"]))
        if (entry.get("onnx_int8") or {}).get("source_sha256") == entry["sha256"]:
            reg = W.read_registry()
            reg["models"][name]["onnx_int8"]["source_sha256"] = sha
            write_bytes(W.registry_path(), (json.dumps(reg, indent=2) + "\n").encode("utf-8"))
        print(f"{name}: {path.name} {before} -> {path.stat().st_size} bytes, sha256 {sha[:12]}... "
              f"(was {entry['sha256'][:12]}...)", flush=True)


if __name__ == "__main__":
    main()
