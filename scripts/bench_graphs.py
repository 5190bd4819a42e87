"""Exported graphs side by side, interleaved, in onnxruntime (fp32) and OpenVINO (bf16 where the CPU
computes it natively), as the onnx and openvino engines run them: CPU time per pair at one thread.

    python scripts/bench_graphs.py A.onnx B.onnx ... [--batch 1] [--rounds 7] [--engines onnx,openvino]
    python scripts/bench_graphs.py A.onnx --profile [--batch 1]

For comparing two versions of a graph (an export of the current tree against the shipped one) on a
machine shared with other work: the graphs alternate round by round (A, B, ..., then the reverse),
each prints its median CPU ms per pair, the ratio to the first graph, and the largest difference of
its H from the first graph's on the same pairs (the bench's 128x128 photo pairs). ``--profile``
prints, per engine, where one graph's time goes: OpenVINO's per-node counters (``PERF_COUNT``),
onnxruntime's profiler, summed by op type.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "src"))


def pairs(batch: int):
    from ihn_cli import evaluate as E

    images, _ = E.bench_images()
    p = E.synthetic_pairs(images, batch, seed=0)
    arr = lambda imgs: np.stack([im.transpose(2, 0, 1) for im in imgs]).astype(np.float32) / 255.0  # noqa: E731
    return arr(p.src), arr(p.tgt)


def engines(paths, kinds):
    from ihn_cli.engine import OnnxEngine
    from ihn_cli.openvino_engine import OpenVinoEngine

    out = {}
    for path in paths:
        for kind in kinds:
            make = OnnxEngine if kind == "onnx" else OpenVinoEngine
            out[(kind, path)] = make(path, threads=1)
    return out


def compare(paths, kinds, batch: int, rounds: int) -> None:
    src, tgt = pairs(batch)
    runs = engines(paths, kinds)
    H = {key: e.run(src, tgt, e.iters, e.scales)[0] for key, e in runs.items()}  # also the warm-up
    cpu = {key: [] for key in runs}
    for r in range(rounds):
        for key in (list(runs) if r % 2 == 0 else list(runs)[::-1]):
            e = runs[key]
            c0 = time.process_time()
            e.run(src, tgt, e.iters, e.scales)
            cpu[key].append((time.process_time() - c0) * 1000.0 / batch)
    for kind in kinds:
        first = (kind, paths[0])
        label = f"{kind} ({runs[first].precision})"
        for path in paths:
            key = (kind, path)
            med = statistics.median(cpu[key])
            print(f"{label} {path}: {med:.1f} ms/pair (cpu), {med / statistics.median(cpu[first]):.3f}x the first, "
                  f"H max diff {np.abs(H[key] - H[first]).max():.1e}", flush=True)


def profile(path, kinds, batch: int, rounds: int) -> None:
    src, tgt = pairs(batch)
    if "openvino" in kinds:
        import openvino as ov

        from ihn_cli.openvino_engine import OpenVinoEngine, bf16_regions, faster_lookup

        e = OpenVinoEngine(path, threads=1)
        graph = e.graph.clone()  # compiled as the engine does, with the per-node counters on
        graph.reshape({"src": list(src.shape), "tgt": list(tgt.shape)})
        faster_lookup(graph)
        if e.precision == "bf16":
            bf16_regions(graph)
        request = e.core.compile_model(graph, "CPU", {"INFERENCE_PRECISION_HINT": ov.Type.f32, "INFERENCE_NUM_THREADS": 1,
                                                      "PERF_COUNT": True}).create_infer_request()
        feed = {"src": src, "tgt": tgt}
        for _ in range(3):
            request.infer(feed)
        by = collections.Counter()
        for _ in range(rounds):
            request.infer(feed)
            for p in request.profiling_info:
                by[f"{p.node_type} ({p.exec_type})"] += p.real_time.total_seconds() * 1000.0
        _print(f"openvino ({e.precision}) {path}", by, rounds * batch)
    if "onnx" in kinds:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tempfile.gettempdir(), "ihn-bench-graphs")
        inference = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        names = [o.name for o in inference.get_outputs()]
        for _ in range(rounds + 1):
            inference.run(names, {"src": src, "tgt": tgt})
        trace = inference.end_profiling()
        with open(trace) as f:
            events = json.load(f)
        os.remove(trace)
        runs = sorted(ev["ts"] + ev["dur"] for ev in events if ev.get("cat") == "Session" and ev["name"] == "model_run")
        by = collections.Counter()
        for ev in events:  # the kernels of all but the first run
            if ev.get("cat") == "Node" and ev["name"].endswith("_kernel_time") and ev["ts"] > runs[0]:
                by[ev["args"]["op_name"]] += ev["dur"] / 1000.0
        _print(f"onnx (fp32) {path}", by, rounds * batch)


def _print(title: str, by: collections.Counter, n: int) -> None:
    total = sum(by.values())
    print(f"{title}: {total / n:.1f} ms/pair in the counters", flush=True)
    for op, ms in by.most_common(15):
        print(f"  {100 * ms / total:5.1f} %  {ms / n:6.2f} ms  {op}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("graphs", nargs="+")
    ap.add_argument("--batch", type=int, default=1, help="pairs per engine call")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--engines", default="onnx,openvino")
    ap.add_argument("--profile", action="store_true", help="per-op profile of the first graph instead")
    args = ap.parse_args()
    from bench_engines import cpu_line

    print(cpu_line(), flush=True)
    kinds = args.engines.split(",")
    if args.profile:
        profile(args.graphs[0], kinds, args.batch, args.rounds)
    else:
        compare(args.graphs, kinds, args.batch, args.rounds)


if __name__ == "__main__":
    main()
