"""The onnx and torch engines side by side on this CPU, interleaved (the machine may be shared).

    python scripts/bench_engines.py [--rounds N] [--models ihn-1s,ihn-2s] [--process-runs N] [--threads T]
                                    [--precision auto|fp32|bf16]

Prints, for each model and batch size (1 and 16), the network's steady-state time per pair on each
engine (torch at ``--precision``, by default auto, its best here; onnx in fp32), medians over
interleaved rounds and their ratio; the GFLOP per pair (convolutions and matrix products, counted
by torch's FlopCounterMode) and the fraction of the compute floor each engine reaches (GFLOP per
pair / time per pair / the throughput of a 64-channel 3x3 convolution on 64x64 maps measured in
the same run, in that engine's precision on torch); and the whole-process time of `ihn align` on
the example pair with each engine (subprocesses, alternated). The CPU's model name and its
bf16/AVX-512/AMX flags come first. With ``--threads 1`` each engine also reports its CPU time per
pair (the process's, which at one thread is the work itself and little affected by other processes
on a shared machine).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FLAGS = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile", "amx_int8")


def cpu_line() -> str:
    name, flags = "unknown CPU", set()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} logical CPUs, flags: {' '.join(f for f in FLAGS if f in flags) or '-'}"


def conv_gflops(precision: str, seconds: float = 1.0) -> float:
    """GFLOP/s of a 64 -> 64 channel 3x3 convolution on a (4, 64, 64, 64) channels-last map (torch)."""
    import torch
    import torch.nn.functional as F

    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    x = torch.randn(4, 64, 64, 64, dtype=dtype).contiguous(memory_format=torch.channels_last)
    w = torch.randn(64, 64, 3, 3, dtype=dtype).contiguous(memory_format=torch.channels_last)
    flop = 2 * 4 * 64 * 64 * 64 * 64 * 9
    with torch.inference_mode():
        for _ in range(3):
            F.conv2d(x, w, padding=1)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            F.conv2d(x, w, padding=1)
            n += 1
    return flop * n / (time.perf_counter() - t0) / 1e9


def gflop_per_pair(name: str) -> float:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from ihn_cli.weights import load_named

    model, _ = load_named(name)
    src, tgt = torch.rand(1, 3, 128, 128), torch.rand(1, 3, 128, 128)
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        model(src, tgt)
    return fc.get_total_flops() / 1e9


def steady(models, batches, rounds: int, threads: int | None, precision: str = "auto") -> None:
    from ihn_cli.api import Aligner

    if threads:
        import torch

        from ihn_cli.engine import set_onnx_threads

        torch.set_num_threads(threads)
        set_onnx_threads(threads)

    for name in models:
        gflop = gflop_per_pair(name)
        engines = {"torch": Aligner.from_pretrained(name, engine="torch", device="cpu", precision=precision),
                   "onnx": Aligner.from_pretrained(name, engine="onnx")}
        rng = np.random.default_rng(0)
        for B in batches:
            src = rng.random((B, 3, 128, 128), dtype=np.float32)
            tgt = np.roll(src, 3, axis=3)
            for al in engines.values():
                for _ in range(2):
                    al.engine.run(src, tgt, al.iters, al.max_scales)
            times = {k: [] for k in engines}
            cpu = {k: [] for k in engines}
            floors = {"fp32": [], "bf16": []}
            for _ in range(rounds):
                for k, al in engines.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    al.engine.run(src, tgt, al.iters, al.max_scales)
                    times[k].append((time.perf_counter() - t0) * 1000.0 / B)
                    cpu[k].append((time.process_time() - c0) * 1000.0 / B)
                for p in floors:
                    floors[p].append(conv_gflops(p, 0.3))
            med = {k: statistics.median(v) for k, v in times.items()}
            floor = {p: statistics.median(v) for p, v in floors.items()}
            parts = []
            for k, al in engines.items():
                frac = gflop / (med[k] / 1000.0) / floor[al.precision]
                parts.append(f"{k} {al.precision} {med[k]:.1f} ms/pair (cpu {statistics.median(cpu[k]):.1f}; "
                             f"{100 * frac:.0f} % of the {al.precision} floor)")
            print(f"{name} batch {B:2d}: " + "; ".join(parts) + f"; torch/onnx time {med['torch'] / med['onnx']:.2f}"
                  f"  [{gflop:.2f} GFLOP/pair; conv fp32 {floor['fp32']:.0f}, bf16 {floor['bf16']:.0f} GFLOP/s]",
                  flush=True)


def whole_process(runs: int) -> None:
    ex = ROOT / "examples"
    times = {"onnx": [], "torch": []}
    for _ in range(runs):
        for engine in times:
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "ihn_cli", "align", str(ex / "coffee_src.jpg"),
                                str(ex / "coffee_tgt.jpg"), "--engine", engine], capture_output=True, text=True)
            times[engine].append(time.perf_counter() - t0)
            assert r.returncode == 0, r.stderr
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"whole process `ihn align` example pair, median of {runs}: onnx {med['onnx']:.2f} s, torch "
          f"{med['torch']:.2f} s, onnx/torch {med['onnx'] / med['torch']:.2f}  "
          f"(all onnx: {', '.join(f'{t:.2f}' for t in times['onnx'])}; torch: "
          f"{', '.join(f'{t:.2f}' for t in times['torch'])})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--models", default="ihn-1s,ihn-2s")
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--process-runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="threads of both engines (default: their own)")
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"), help="the torch engine's")
    args = ap.parse_args()
    print(cpu_line(), flush=True)
    if args.process_runs:
        whole_process(args.process_runs)
    if args.rounds:
        steady(args.models.split(","), [int(b) for b in args.batches.split(",")], args.rounds, args.threads,
               args.precision)


if __name__ == "__main__":
    main()
