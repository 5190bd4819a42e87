"""The onnx, openvino (where installed) and torch engines side by side on this CPU, interleaved (the
machine may be shared).

    python scripts/bench_engines.py [--rounds N] [--models ihn-1s,ihn-2s] [--process-runs N] [--threads T]
                                    [--precision auto|fp32|bf16|fp32,bf16] [--batch-pairs N [--batch-runs R]]

Prints, for each model and batch size (1 and 16), the network's steady-state time per pair on each
engine (torch at each ``--precision``, by default auto, its best here; onnx in fp32), medians over
interleaved rounds and their ratio; the GFLOP per pair (convolutions and matrix products, counted
by torch's FlopCounterMode) and the fraction of the compute floor each engine reaches (GFLOP per
pair / time per pair / the throughput of a 64-channel 3x3 convolution on 64x64 maps measured in
the same run, in that engine's precision on torch); SIFT+RANSAC's time per pair on the same pairs
(128x128 crops of the example photograph, the paper's protocol), in the same rounds; and the
whole-process time of `ihn align` on the example pair with each engine (subprocesses of the
`ihn` console script, the package byte-compiled first as an install does; alternated); with ``--batch-pairs N``, ``ihn align --batch`` over N pairs of 320x240 JPEGs (the
example photograph and its copy under a random homography, corners moved by up to 24 px) with
each engine, alternated, in seconds per pair. The CPU's model name and its bf16/AVX-512/AMX flags come first. Each engine also
reports its CPU time per pair (the process's: at one thread, the work itself, little affected by
other processes on a shared machine).
"""

from __future__ import annotations

import argparse
import json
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


def openvino_available() -> bool:
    from ihn_cli.engine import openvino_available

    return openvino_available()


def sift_ms(pairs) -> tuple[float, float]:
    """SIFT+RANSAC's mean (wall, CPU) time per pair, ms, over ``pairs`` (uint8 RGB arrays)."""
    from ihn_cli.evaluate.baselines import sift_ransac

    t0, c0 = time.perf_counter(), time.process_time()
    for s, t in pairs:
        sift_ransac(s, t)
    return ((time.perf_counter() - t0) * 1000.0 / len(pairs), (time.process_time() - c0) * 1000.0 / len(pairs))


def steady(models, batches, rounds: int, threads: int | None, precisions=("auto",)) -> None:
    import cv2

    from ihn_cli import evaluate as E
    from ihn_cli.api import Aligner

    if threads:
        import torch

        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
    images, _ = E.bench_images()

    for name in models:
        gflop = gflop_per_pair(name)
        engines = {f"torch {p}": Aligner.from_pretrained(name, engine="torch", device="cpu", precision=p)
                   for p in precisions}
        engines["onnx"] = Aligner.from_pretrained(name, engine="onnx", many=True, threads=threads)
        if openvino_available():  # at its best precision here (bf16 where the CPU computes it natively)
            engines["openvino"] = Aligner.from_pretrained(name, engine="openvino", threads=threads)
        for B in batches:
            pairs = E.synthetic_pairs(images, B, seed=0)
            items = list(zip(pairs.src, pairs.tgt))
            as_input = lambda imgs: np.stack([im.transpose(2, 0, 1) for im in imgs]).astype(np.float32) / 255.0  # noqa: E731
            src, tgt = as_input(pairs.src), as_input(pairs.tgt)
            for al in engines.values():
                for _ in range(2):
                    al.engine.run(src, tgt, al.iters, al.max_scales)
            times = {k: [] for k in engines}
            cpu = {k: [] for k in engines}
            floors = {"fp32": [], "bf16": []}
            sift = []
            for r in range(rounds):
                for k, al in (list(engines.items()) if r % 2 == 0 else list(engines.items())[::-1]):
                    t0, c0 = time.perf_counter(), time.process_time()
                    al.engine.run(src, tgt, al.iters, al.max_scales)
                    times[k].append((time.perf_counter() - t0) * 1000.0 / B)
                    cpu[k].append((time.process_time() - c0) * 1000.0 / B)
                sift.append(sift_ms(items))
                for p in floors:
                    floors[p].append(conv_gflops(p, 0.3))
            med = {k: statistics.median(v) for k, v in times.items()}
            med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
            floor = {p: statistics.median(v) for p, v in floors.items()}
            parts = []
            for k, al in engines.items():
                frac = gflop / (med[k] / 1000.0) / floor[al.precision]
                ratio = "" if k == "onnx" else (f", {k}/onnx {med[k] / med['onnx']:.2f} "
                                                f"(cpu {med_cpu[k] / med_cpu['onnx']:.2f})")
                parts.append(f"{k} {med[k]:.1f} ms/pair (cpu {med_cpu[k]:.1f}; {100 * frac:.0f} % of the "
                             f"{al.precision} floor{ratio})")
            print(f"{name} batch {B:2d}: " + "; ".join(parts) + f"; SIFT+RANSAC {statistics.median(w for w, _ in sift):.1f}"
                  f" ms/pair (cpu {statistics.median(c for _, c in sift):.1f})"
                  f"  [{gflop:.2f} GFLOP/pair; conv fp32 {floor['fp32']:.0f}, bf16 {floor['bf16']:.0f} GFLOP/s]",
                  flush=True)
            if "openvino" in engines:
                print(f"{name} batch {B:2d}: " + "; ".join(
                    f"{k}/openvino {med[k] / med['openvino']:.2f} (cpu {med_cpu[k] / med_cpu['openvino']:.2f})"
                    for k in engines if k != "openvino"), flush=True)


def ihn_command() -> tuple[list[str], str]:
    """The ``ihn`` command to time and what it is: the console script next to this Python (what a
    user runs), else ``python -m ihn_cli``; the package byte-compiled first, as an install does (an
    editable install otherwise leaves that to each run where ``PYTHONDONTWRITEBYTECODE`` is set)."""
    import compileall
    import importlib.metadata

    import ihn_cli

    compileall.compile_dir(str(Path(ihn_cli.__file__).parent), quiet=1)
    try:
        direct = json.loads(importlib.metadata.distribution("ihn-cli").read_text("direct_url.json") or "{}")
        kind = "an editable install" if direct.get("dir_info", {}).get("editable") else "a regular install"
    except importlib.metadata.PackageNotFoundError:
        kind = "not installed (on sys.path)"
    script = Path(sys.executable).with_name("ihn")
    if script.is_file():
        return [str(script)], f"the `ihn` console script, {kind}, byte-compiled"
    return [sys.executable, "-m", "ihn_cli"], f"`python -m ihn_cli`, {kind}, byte-compiled"


def whole_process(runs: int) -> None:
    """``ihn align`` of the example pair in subprocesses (defaults but the engine), the engines
    alternated (ABBA...); wall and CPU (user + system) seconds per run."""
    import resource

    def cpu_s() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    ex = ROOT / "examples"
    ihn, what = ihn_command()
    print(f"whole process: {what}", flush=True)
    times = {"onnx": [], "torch": []}
    cpu = {"onnx": [], "torch": []}
    for i in range(runs):
        for engine in (("onnx", "torch") if i % 2 == 0 else ("torch", "onnx")):
            t0, c0 = time.perf_counter(), cpu_s()
            r = subprocess.run([*ihn, "align", str(ex / "coffee_src.jpg"),
                                str(ex / "coffee_tgt.jpg"), "--engine", engine], capture_output=True, text=True)
            times[engine].append(time.perf_counter() - t0)
            cpu[engine].append(cpu_s() - c0)
            assert r.returncode == 0, r.stderr
    med = {k: statistics.median(v) for k, v in times.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    print(f"whole process `ihn align` example pair, median of {runs}: onnx {med['onnx']:.2f} s, torch "
          f"{med['torch']:.2f} s, onnx/torch {med['onnx'] / med['torch']:.2f}; cpu onnx {med_cpu['onnx']:.2f} s, "
          f"torch {med_cpu['torch']:.2f} s, onnx/torch {med_cpu['onnx'] / med_cpu['torch']:.2f}  "
          f"(all onnx: {', '.join(f'{t:.2f}' for t in times['onnx'])}; torch: "
          f"{', '.join(f'{t:.2f}' for t in times['torch'])})", flush=True)


def batch_file(folder: Path, n: int) -> Path:
    """``n`` pairs of 320x240 JPEGs in ``folder`` and the tab-separated list of them."""
    import cv2

    photo = cv2.resize(cv2.imread(str(ROOT / "examples" / "coffee_tgt.jpg")), (320, 240), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(folder / "tgt.jpg"), photo, [cv2.IMWRITE_JPEG_QUALITY, 92])
    rng = np.random.default_rng(0)
    corners = np.float32([[0, 0], [319, 0], [319, 239], [0, 239]])
    lines = []
    for i in range(n):
        moved = (corners + rng.uniform(-24, 24, (4, 2))).astype(np.float32)
        src_H_tgt = cv2.getPerspectiveTransform(corners, moved)
        src = cv2.warpPerspective(photo, src_H_tgt, (320, 240), borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(str(folder / f"src{i:04d}.jpg"), src, [cv2.IMWRITE_JPEG_QUALITY, 92])
        lines.append(f"{folder / f'src{i:04d}.jpg'}\t{folder / 'tgt.jpg'}\n")
    listing = folder / "pairs.tsv"
    listing.write_text("".join(lines))
    return listing


def batch(n: int, runs: int) -> None:
    """``ihn align --batch`` over ``n`` pairs with each engine (openvino where installed), alternated:
    seconds per pair."""
    import importlib.util
    import resource
    import tempfile

    def cpu_s() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    ihn, what = ihn_command()
    print(f"--batch: {what}", flush=True)
    with tempfile.TemporaryDirectory(prefix="ihn-bench-batch-") as d:
        listing = batch_file(Path(d), n)
        engines = ["onnx", "torch"] + (["openvino"] if importlib.util.find_spec("openvino") else [])
        wall, cpu = {e: [] for e in engines}, {e: [] for e in engines}
        for i in range(runs):
            for engine in (engines if i % 2 == 0 else engines[::-1]):
                t0, c0 = time.perf_counter(), cpu_s()
                r = subprocess.run([*ihn, "align", "--batch", str(listing), "--engine", engine],
                                   capture_output=True, text=True)
                wall[engine].append((time.perf_counter() - t0) / n)
                cpu[engine].append((cpu_s() - c0) / n)
                assert r.returncode == 0, r.stderr
                records = [json.loads(line) for line in r.stdout.splitlines()]
                assert len(records) == n and all("homography" in rec for rec in records), r.stdout[-500:]
        print(f"`ihn align --batch` over {n} pairs of 320x240 JPEGs, median of {runs}, s per pair: "
              + "; ".join(f"{k} {statistics.median(wall[k]):.3f} (cpu {statistics.median(cpu[k]):.3f}; all "
                          f"{', '.join(f'{t:.3f}' for t in wall[k])})" for k in wall), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--models", default="ihn-1s,ihn-2s")
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--process-runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="threads of both engines (default: their own)")
    ap.add_argument("--precision", default="auto",
                    help="the torch engine's: auto, fp32 or bf16, or several (fp32,bf16), each timed")
    ap.add_argument("--batch-pairs", type=int, default=0, help="time `ihn align --batch` over this many pairs")
    ap.add_argument("--batch-runs", type=int, default=2, help="runs of each engine for --batch-pairs")
    args = ap.parse_args()
    print(cpu_line(), flush=True)
    if args.process_runs:
        whole_process(args.process_runs)
    if args.batch_pairs:
        batch(args.batch_pairs, args.batch_runs)
    if args.rounds:
        steady(args.models.split(","), [int(b) for b in args.batches.split(",")], args.rounds, args.threads,
               args.precision.split(","))


if __name__ == "__main__":
    main()
