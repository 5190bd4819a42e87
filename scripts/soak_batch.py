"""Soak test of ``ihn align --batch``: many lines, a tenth of them bad in every way we know.

    python scripts/soak_batch.py [--lines 1000] [--small 100] [--model ihn-1s] [--options '...'] [--keep DIR]
                                 [--no-large]

Writes a folder of inputs (good pairs, a float32 TIFF, a large JPEG, a flat 10000x9999 PNG, and
every kind of bad input: a FIFO, /dev/zero and a JPEG padded to 2 GiB among them), then:

1. runs ``ihn align --batch`` on a file of ``--lines`` lines and on one of ``--small`` lines of
   the same mix (each in its own process, peak RSS from ``wait4``);
2. checks that every line has exactly one record, in order, with its line number; that every
   good pair has a homography; that every bad line has an ``"error"``; that stderr is one line;
3. checks that the peak RSS of the long run is within 10 % of the short run's;
4. runs ``ihn align SRC TGT`` once per bad kind that a single pair can have, for its exit code.

Prints a Markdown report (the table in docs/reliability.md) and exits 1 if a check failed.
Not part of the test suite: it takes minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
LONG_NAME = "0" * 300  # one path component of 300 bytes: ENAMETOOLONG
HUGE_LINE_BYTES = 2 << 20  # a line of 2 MB (the limit is 16 KB): skipped, never held or echoed


def _png_zero(path: Path, w: int, h: int) -> None:
    """An all-zero 8-bit gray PNG of w x h, written row by row (a few hundred KB on disk)."""
    raw = zlib.compressobj(9)
    row = b"\x00" * (w + 1)  # filter byte + w zero pixels
    body = b"".join(raw.compress(row) for _ in range(h)) + raw.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b""))


def make_inputs(d: Path) -> dict:
    """The input files; returns ``{kind: (line_bytes, expect, single_args|None)}``.

    ``expect`` is "answer" (a homography), "error" (an error record) or "record" (either).
    ``single_args`` are the SRC TGT [-o OUT] of the same case as one ``ihn align``, where there is one.
    """
    src = cv2.imread(str(ROOT / "examples" / "coffee_src.jpg"))
    tgt = cv2.imread(str(ROOT / "examples" / "coffee_tgt.jpg"))
    cv2.imwrite(str(d / "src.jpg"), src)
    cv2.imwrite(str(d / "tgt.jpg"), tgt)
    cv2.imwrite(str(d / "tgt.png"), tgt)
    big = cv2.resize(tgt, (6000, 4500), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(d / "big.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    _png_zero(d / "flat.png", 10000, 9999)  # just under the 100-Mpx limit
    _png_zero(d / "bomb.png", 10001, 10000)  # just over it
    (d / "trunc.jpg").write_bytes((d / "src.jpg").read_bytes()[:3000])
    (d / "random.png").write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    (d / "empty.png").write_bytes(b"")
    cv2.imwrite(str(d / "tiny.png"), np.zeros((1, 1, 3), np.uint8))
    (d / "folder.png").mkdir(exist_ok=True)
    for a, b in (("loop1.png", "loop2.png"), ("loop2.png", "loop1.png")):
        if not (d / a).is_symlink():
            os.symlink(b, d / a)
    (d / "out").mkdir(exist_ok=True)
    if not (d / "pipe.png").exists():
        os.mkfifo(d / "pipe.png")  # a FIFO nobody writes: reading it would wait for ever
    with open(d / "padded.jpg", "wb") as f:  # a real JPEG padded to 2 GiB (sparse: no disk used)
        f.write((d / "src.jpg").read_bytes())
        f.truncate(2 << 30)
    cv2.imwrite(str(d / "narrow.png"), np.zeros((3, 20000), np.uint8))
    cv2.imwrite(str(d / "float.tif"), src.astype(np.float32) / 255)  # float32 RGB TIFF
    (d / "garbage.tif").write_bytes(b"II*\x00" + np.random.default_rng(1).bytes(3000))
    s, t = str(d / "src.jpg"), str(d / "tgt.jpg")
    out = str(d / "out" / "w.png")
    k = {
        "good pair": (f"{s}\t{t}", "answer", None),
        "good pair, swapped, PNG target": (f"{t}\t{d / 'tgt.png'}", "answer", None),
        "good pair with an output": (f"{s}\t{t}\t{out}", "answer", None),
        "large JPEG (6000x4500)": (f"{d / 'big.jpg'}\t{t}", "answer", None),
        "flat 10000x9999 PNG": (f"{d / 'flat.png'}\t{t}", "record", [str(d / "flat.png"), t]),
        "float32 RGB TIFF": (f"{d / 'float.tif'}\t{t}", "answer", [str(d / "float.tif"), t]),
        # bad
        "missing image": (f"{d / 'nope.jpg'}\t{t}", "error", [str(d / "nope.jpg"), t]),
        "truncated JPEG": (f"{d / 'trunc.jpg'}\t{t}", "error", [str(d / "trunc.jpg"), t]),
        "random bytes": (f"{d / 'random.png'}\t{t}", "error", [str(d / "random.png"), t]),
        "empty file": (f"{d / 'empty.png'}\t{t}", "error", [str(d / "empty.png"), t]),
        "1x1 image": (f"{d / 'tiny.png'}\t{t}", "error", [str(d / "tiny.png"), t]),
        "over 100 Mpx (10001x10000)": (f"{d / 'bomb.png'}\t{t}", "error", [str(d / "bomb.png"), t]),
        "a directory": (f"{d / 'folder.png'}\t{t}", "error", [str(d / "folder.png"), t]),
        "symlink loop": (f"{d / 'loop1.png'}\t{t}", "error", [str(d / "loop1.png"), t]),
        "a FIFO": (f"{d / 'pipe.png'}\t{t}", "error", [str(d / "pipe.png"), t]),
        "/dev/zero": (f"/dev/zero\t{t}", "error", ["/dev/zero", t]),
        "JPEG padded to 2 GiB": (f"{d / 'padded.jpg'}\t{t}", "error", [str(d / "padded.jpg"), t]),
        "20000x3 PNG": (f"{d / 'narrow.png'}\t{t}", "error", [str(d / "narrow.png"), t]),
        "corrupt TIFF": (f"{d / 'garbage.tif'}\t{t}", "error", [str(d / "garbage.tif"), t]),
        "input name too long (300 bytes)": (f"{d / LONG_NAME}.png\t{t}", "error", [f"{d / LONG_NAME}.png", t]),
        "output name too long": (f"{s}\t{t}\t{d / LONG_NAME}.png", "error", [s, t, "-o", f"{d / LONG_NAME}.png"]),
        "output folder missing": (f"{s}\t{t}\t{d / 'nodir' / 'w.png'}", "error", [s, t, "-o", str(d / "nodir" / "w.png")]),
        "output not writable": (f"{s}\t{t}\t/proc/w.png", "error", [s, t, "-o", "/proc/w.png"]),
        "output format unknown": (f"{s}\t{t}\t{d / 'w.xyz'}", "error", [s, t, "-o", str(d / "w.xyz")]),
        "output is the source": (f"{s}\t{t}\t{s}", "error", [s, t, "-o", s]),
        "not UTF-8": (f"{s}\t{t}".encode() + b"\xff", "error", None),
        "NUL byte": (f"{s}\t{t}\x00", "error", None),
        "one column": (s, "error", None),
        "four columns": (f"{s}\t{t}\t{out}\tx", "error", None),
        "'-' in a line": (f"-\t{t}", "error", None),
        f"line of {HUGE_LINE_BYTES >> 20} MB": (b"x" * HUGE_LINE_BYTES, "error", None),
    }
    return {kind: (line.encode() if isinstance(line, str) else line, expect, single)
            for kind, (line, expect, single) in k.items()}


def batch_lines(kinds: dict, n: int, large: bool = True) -> list[tuple[str, bytes, str]]:
    """``n`` lines: 90 % good (1 in 50 of them the large JPEG, 1 in 100 the flat PNG, unless not
    ``large``), 10 % bad, the bad kinds in turn; ``[(kind, line, expect)]``."""
    good = ["good pair", "good pair, swapped, PNG target", "good pair with an output", "float32 RGB TIFF"]
    bad = [k for k, (_, e, _) in kinds.items() if e == "error"]
    out = []
    g = b = 0
    for i in range(n):
        if i % 10 == 9:
            kind = bad[b % len(bad)]
            b += 1
        else:
            kind = ("flat 10000x9999 PNG" if large and g % 100 == 50 else
                    "large JPEG (6000x4500)" if large and g % 50 == 25 else good[g % len(good)])
            g += 1
        line, expect, _ = kinds[kind]
        out.append((kind, line, expect))
    return out


def run_batch(ihn: list[str], options: list[str], path: Path) -> dict:
    """Run ``ihn align --batch path``; its records, stderr, exit code, wall time and peak RSS."""
    t0 = time.perf_counter()
    with open(path.with_suffix(".out"), "wb") as out, open(path.with_suffix(".err"), "wb") as err:
        p = subprocess.Popen([*ihn, "align", *options, "--batch", str(path)], stdout=out, stderr=err)
        _, status, usage = os.wait4(p.pid, 0)  # this child's own rusage: its peak RSS
    records = [json.loads(x) for x in path.with_suffix(".out").read_text().splitlines()]
    return {"records": records, "stderr": path.with_suffix(".err").read_text(),
            "rc": os.waitstatus_to_exitcode(status), "seconds": time.perf_counter() - t0,
            "rss_mb": usage.ru_maxrss / 1024}


def check(lines, res) -> list[str]:
    problems = []
    recs = res["records"]
    if [r.get("line") for r in recs] != list(range(1, len(lines) + 1)):
        problems.append(f"records' line numbers are not 1..{len(lines)} in order")
    for (kind, _, expect), rec in zip(lines, recs):
        if expect == "answer" and "homography" not in rec:
            problems.append(f"line {rec.get('line')} ({kind}): no answer: {rec.get('error')}")
        elif expect == "error" and "error" not in rec:
            problems.append(f"line {rec.get('line')} ({kind}): no error record")
        if len(json.dumps(rec)) > 20_000:
            problems.append(f"line {rec.get('line')} ({kind}): record of {len(json.dumps(rec))} characters")
    if res["stderr"].count("\n") != 1 or not res["stderr"].startswith("Error: "):
        problems.append(f"stderr is not one Error: line: {res['stderr'][:200]!r}")
    if res["rc"] != 1:
        problems.append(f"exit code {res['rc']}, expected 1 (some pairs failed)")
    return problems


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
        name = next(line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name"))
        flags = next(line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags"))
        wanted = [x for x in ("avx512f", "avx512_bf16", "amx_bf16") if x in flags]
        return f"{name}, {os.cpu_count()} cores" + (f" ({', '.join(wanted)})" if wanted else "")
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lines", type=int, default=1000)
    ap.add_argument("--small", type=int, default=100)
    ap.add_argument("--model", default=None, help="passed to ihn align as --model (default: its default)")
    ap.add_argument("--keep", default=None, help="build the inputs in this folder and keep them")
    ap.add_argument("--options", default="", help="more ihn align options, e.g. '--passes 1 --refine none'")
    ap.add_argument("--no-large", action="store_true",
                    help="good lines of small images only (no 6000x4500 JPEG, no 10000x9999 PNG): a quicker run")
    args = ap.parse_args()

    ihn = [sys.executable, "-m", "ihn_cli"]
    model = (["--model", args.model] if args.model else []) + args.options.split()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.keep or tmp).resolve()
        d.mkdir(parents=True, exist_ok=True)
        kinds = make_inputs(d)
        runs = {}
        for n in (args.small, args.lines):
            lines = batch_lines(kinds, n, large=not args.no_large)
            path = d / f"batch{n}.tsv"
            path.write_bytes(b"".join(line + b"\n" for _, line, _ in lines))
            res = run_batch(ihn, model, path)
            runs[n] = (lines, res)
        singles = {}
        for kind, (_, expect, single) in kinds.items():
            if single is not None:
                p = subprocess.run([*ihn, "align", *single, *model], capture_output=True, text=True, timeout=600)
                singles[kind] = (p.returncode, p.stderr.strip().splitlines())

    problems = []
    print(f"CPU: {cpu_name()}")
    print(f"Command: ihn align {' '.join(model)} --batch FILE".replace("  ", " "))
    print()
    print("| run | lines | bad lines | answers | error records | wall s | peak RSS MB |")
    print("|---|---|---|---|---|---|---|")
    for n, (lines, res) in runs.items():
        bad = sum(e == "error" for _, _, e in lines)
        answers = sum("homography" in r for r in res["records"])
        errors = sum("error" in r for r in res["records"])
        print(f"| `--batch` | {n} | {bad} | {answers} | {errors} | {res['seconds']:.1f} | {res['rss_mb']:.0f} |")
        problems += [f"{n} lines: {p}" for p in check(lines, res)]
    small, large = runs[args.small][1]["rss_mb"], runs[args.lines][1]["rss_mb"]
    ratio = large / small
    print()
    print(f"Peak RSS, {args.lines} lines / {args.small} lines: {ratio:.3f}")
    if ratio > 1.10:
        problems.append(f"peak RSS grew {ratio:.3f}x from {args.small} to {args.lines} lines (limit 1.10)")
    print()
    print("| input | in a batch | `ihn align SRC TGT` exit code | message |")
    print("|---|---|---|---|")
    first = runs[args.lines][0]
    records = runs[args.lines][1]["records"]
    by_kind = {}
    for (kind, _, _), rec in zip(first, records):
        by_kind.setdefault(kind, rec)
    for kind, (_, expect, single) in kinds.items():
        rec = by_kind.get(kind)
        in_batch = "-" if rec is None else ("answer" if "homography" in rec else "error record")
        code, msg = singles.get(kind, (None, []))
        text = (msg[-1] if msg else "").replace(str(d), "DIR").replace("|", "\\|")
        text = text.replace(LONG_NAME, "000…")
        if len(text) > 110:
            text = text[:107] + "..."
        print(f"| {kind} | {in_batch} | {'-' if code is None else code} | {text} |")
    print()
    if problems:
        print("FAILED:")
        for p in problems:
            print(f"- {p}")
        return 1
    print("All checks passed: every line one record in order, every good pair answered, every bad line an "
          "error record with its line number, stderr one line, peak RSS within 10 %.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
