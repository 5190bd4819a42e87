"""Median training-step time at batch 8, bf16 autocast and fp32 (random inputs, random-init presets).

    python scripts/train_step_speed.py                       # ihn-1s and ihn-2s, bf16 and fp32
    python scripts/train_step_speed.py ihn-2s --bf16-only --freeze est1. --freeze encoder.unit2. \
        --freeze encoder.proj_q. --jitter 4                  # the shipped ihn-2s recipe's step
"""
import argparse
import time

import torch

from ihn_cli.runtime import keep_freed_memory

keep_freed_memory()  # as `ihn train` does (glibc would page-fault the big buffers in at every step)
from ihn_cli.model import PRESETS, build_model  # noqa: E402
from ihn_cli.train import freeze_parameters, sequence_loss  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("models", nargs="*", default=["ihn-1s", "ihn-2s"])
ap.add_argument("--freeze", action="append", default=[], help="as ihn train --freeze (repeatable)")
ap.add_argument("--jitter", type=float, default=0.0, help="--scale2-jitter of ihn train")
ap.add_argument("--bf16-only", action="store_true")
args = ap.parse_args()
for name in args.models:
    torch.manual_seed(0)
    m = build_model(PRESETS[name])
    m.train()
    freeze_parameters(m, args.freeze)  # as `ihn train --freeze` does ('scale1' included)
    B = 8
    s = torch.rand(B, 3, 128, 128); t = torch.rand(B, 3, 128, 128); gt = torch.randn(B, 4, 2) * 10
    for prec in ["bf16"] if args.bf16_only else ["bf16", "fp32"]:
        def step():
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
                o = m(s, t, iters=6, h1_jitter=args.jitter)
            sequence_loss(o["disps"], gt, o["scale_iters"], 0.85).backward()
            return time.perf_counter() - t0
        step()
        med = sorted(step() for _ in range(5))[2]
        print(f"{name} train step batch {B} {prec}: {med:.3f} s = {B / med:.1f} pairs/s")
