"""The torch engine: the PyTorch model, fp32 or bf16, on the CPU or CUDA (see :mod:`ihn_cli.engine`)."""

from __future__ import annotations

import copy

import numpy as np
import torch

from . import host as hostinfo
from . import precision as prec
from .engine import CPU_CHUNK
from .errors import ModelError
from .host import Host
from .model.packed import pack_convolutions

__all__ = ["TorchEngine", "resolve_device"]


def resolve_device(device) -> torch.device:
    """``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N`` -> a torch device; ModelError otherwise."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ModelError(f"unknown device '{device}'", hint="use auto, cpu or cuda") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ModelError("CUDA was requested but is not available", hint="use --device cpu or auto")
    if dev.type not in ("cpu", "cuda"):
        raise ModelError(f"unsupported device '{device}'", hint="use auto, cpu or cuda")
    return dev


class TorchEngine:
    """Runs an :class:`ihn_cli.model.IHN` (or a module with its interface).

    Args:
        model: the network; not changed (bf16 runs a copy).
        config: its ``build_model`` config (``iters``, ``scales``).
        device: ``auto``, ``cpu``, ``cuda`` or a torch device.
        precision: ``auto``, ``fp32`` or ``bf16`` (see :mod:`ihn_cli.precision`: bf16 only where the
            device computes it natively, else fp32).
        threads: torch's CPU threads (per process: ``torch.set_num_threads``; None: as they are).
        host: the machine's capabilities (None: :func:`ihn_cli.host.detect`).
    """

    name = "torch"
    fixed = False  # any iterations, fewer scales

    def __init__(self, model, config: dict, *, device="auto", precision: str = "auto", threads: int | None = None,
                 host: Host | None = None):
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.threads = torch.get_num_threads()
        self.torch_device = resolve_device(device)
        self.device = self.torch_device.type
        choice = prec.choose(precision, self.device, host=host or hostinfo.detect(),
                             device_index=self.torch_device.index)
        self.precision, self.precision_reason = choice.precision, choice.reason
        self.config = dict(config)
        self.iters, self.scales = int(config.get("iters", 6)), int(config.get("scales", 1))
        if self.precision == "bf16":
            # bf16 weights rather than autocast alone: autocast re-casts every convolution's fp32
            # weights at every call, six times per estimator. A copy, so the caller's model is untouched.
            model = copy.deepcopy(model).to(dtype=torch.bfloat16)
        self.model = model.to(self.torch_device).eval()
        if self.precision == "bf16" and self.device == "cpu":
            # oneDNN weights reordered once, not per call (model.packed). On the copy only; the fp32
            # path stays plain PyTorch, the reference the bf16 path is measured against.
            pack_convolutions(self.model)

    def autocast(self):
        """The autocast context the network runs under (bf16 or disabled)."""
        return torch.autocast(device_type=self.device, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def run(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` float32 x 2 -> (model-frame H ``(B, 3, 3)`` float64, mask ``(B, h, w)`` or None)."""
        src = torch.from_numpy(np.ascontiguousarray(src, np.float32)).to(self.torch_device)
        tgt = torch.from_numpy(np.ascontiguousarray(tgt, np.float32)).to(self.torch_device)
        # On a CPU the network takes at most CPU_CHUNK pairs at a time: larger batches spill the
        # caches and get slower per pair (docs/benchmarks.md). A GPU takes the whole batch.
        step = CPU_CHUNK if self.device == "cpu" else len(src)
        Hs, masks = [], []
        with torch.inference_mode(), self.autocast():
            for i in range(0, len(src), step):
                out = self.model(src[i : i + step], tgt[i : i + step], iters=iters, scales=scales)
                Hs.append(out["H"].float().cpu())
                if out.get("mask") is not None:
                    masks.append(out["mask"].float().cpu())
        H = torch.cat(Hs).numpy().astype(np.float64)
        mask = torch.cat(masks).numpy()[:, 0] if masks else None
        return H, mask
