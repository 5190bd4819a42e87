"""Median training-step time of ihn-1s and ihn-2s at batch 8, bf16 autocast and fp32 (random inputs)."""
import torch, time
from ihn_cli.runtime import keep_freed_memory
keep_freed_memory()  # as `ihn train` does (glibc would page-fault the big buffers in at every step)
from ihn_cli.model import PRESETS, build_model
from ihn_cli.train import sequence_loss
for name in ["ihn-1s", "ihn-2s"]:
    torch.manual_seed(0)
    m = build_model(PRESETS[name])
    B = 8
    s = torch.rand(B, 3, 128, 128); t = torch.rand(B, 3, 128, 128); gt = torch.randn(B, 4, 2) * 10
    for prec in ["bf16", "fp32"]:
        def step():
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
                o = m(s, t, iters=6)
            sequence_loss(o["disps"], gt, o["scale_iters"], 0.85).backward()
            return time.perf_counter() - t0
        step()
        med = sorted(step() for _ in range(5))[2]
        print(f"{name} train step batch {B} {prec}: {med:.3f} s = {B / med:.1f} pairs/s")
