"""The network's speed, an fp32 graph against its int8 graph, interleaved in one process.

    python scripts/int8_speed.py weights/ihn-1s.onnx weights/ihn-1s-int8.onnx --photos TRAIN/ --threads 1,2

Each round runs one pair on each graph (the order alternating), so that a machine's load falls on
both alike; prints the medians, their ratio and the median of the per-round ratios.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort

from ihn_cli.data import PairOptions, PairSource, load_folder


def session(path: str, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fp32")
    ap.add_argument("int8")
    ap.add_argument("--photos", required=True, help="a folder of photos the pairs are made from")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--rounds", type=int, default=100)
    args = ap.parse_args()
    images, _ = load_folder(args.photos)
    src, tgt, _ = PairSource(images, PairOptions()).batch(777, 0, 8)
    for threads in (int(t) for t in args.threads.split(",")):
        a, b = session(args.fp32, threads), session(args.int8, threads)
        feeds = [{"src": src[i : i + 1], "tgt": tgt[i : i + 1]} for i in range(len(src))]
        for s in (a, b):
            for feed in feeds[:3]:
                s.run(["H"], feed)
        times = {a: [], b: []}
        for r in range(args.rounds):
            for s in ((a, b) if r % 2 == 0 else (b, a)):
                t0 = time.perf_counter()
                s.run(["H"], feeds[r % len(feeds)])
                times[s].append((time.perf_counter() - t0) * 1000)
        ta, tb = np.array(times[a]), np.array(times[b])
        print(f"threads {threads}: {args.rounds} rounds, fp32 median {np.median(ta):.1f} ms, int8 median "
              f"{np.median(tb):.1f} ms, ratio of medians {np.median(ta) / np.median(tb):.2f}, "
              f"median per-round ratio {np.median(ta / tb):.2f}", flush=True)


if __name__ == "__main__":
    main()
