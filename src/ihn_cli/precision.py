"""Which numeric precision the network runs in: bf16 only where the device computes it natively.

bf16 where the hardware has no bf16 arithmetic is emulated and slower than fp32 (several times on an
AVX-512 CPU without AVX512-BF16), so ``auto``, and ``bf16`` asked for, ask the hardware:

* CUDA: bf16 when the GPU computes it (compute capability 8.0, Ampere, or later).
* CPU: bf16 when the CPU has AMX-BF16 or AVX512-BF16 (ARM: bf16), as the :class:`ihn_cli.host.Host`
  says (read from ``/proc/cpuinfo`` on Linux). Where the flags cannot be read (macOS, Windows),
  fp32: the portable choice, never slow.

This module does not import torch (the onnx engine's path stays without it); the CUDA check
imports it only when asked about a CUDA device.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import host as hostinfo
from .host import Host

__all__ = ["PRECISIONS", "Choice", "choose", "cpu_choice", "cuda_bf16_native"]

PRECISIONS = ("auto", "fp32", "bf16")


@dataclass(frozen=True)
class Choice:
    """A resolved precision: ``precision`` is ``fp32`` or ``bf16``; ``reason`` one line on why."""

    precision: str
    reason: str


def cuda_bf16_native(device_index: int | None = None) -> bool:
    """Whether the CUDA device computes bf16 natively (compute capability >= 8.0)."""
    import torch

    if not torch.cuda.is_available():
        return False
    major, _ = torch.cuda.get_device_capability(device_index)
    return major >= 8


def choose(requested: str, device_type: str, *, host: Host | None = None, engine: str = "torch",
           device_index: int | None = None) -> Choice:
    """Resolve ``requested`` (``auto``, ``fp32`` or ``bf16``) for a ``cpu`` or ``cuda`` device of
    ``host`` (None: :func:`ihn_cli.host.detect`).

    The rule: bf16 only where the device computes it natively. ``auto`` gives bf16 there, fp32
    elsewhere; ``bf16`` asked for where the device has no native bf16 gives fp32 (emulated bf16 is
    several times slower than fp32), with a reason that says so (the caller warns: see
    :func:`ihn_cli.engine.open_engine`); ``fp32`` is kept. The onnx engine's ``auto`` is fp32
    (onnxruntime's CPU provider has no bf16 convolutions).

    Raises ValueError for an unknown precision.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"unknown precision '{requested}'")
    if requested == "fp32":
        return Choice("fp32", "asked for")
    if requested == "auto" and engine == "onnx":
        return Choice("fp32", "the onnx engine computes in fp32")
    if device_type == "cuda":
        native = cuda_bf16_native(device_index)
        auto = (Choice("bf16", "the GPU computes bf16 natively") if native
                else Choice("fp32", "the GPU has no native bf16 (compute capability < 8.0)"))
    else:
        auto = cpu_choice(host or hostinfo.detect())
    if requested == "auto":
        return auto
    if auto.precision == "bf16":
        return Choice("bf16", "asked for")
    return Choice("fp32", "bf16 asked for, but " + auto.reason)


def cpu_choice(host: Host) -> Choice:
    """``auto`` on ``host``'s CPU: bf16 where it computes bf16 natively, else fp32, with the reason."""
    if host.cpu_flags is None:
        return Choice("fp32", "the CPU's flags cannot be read here; fp32 is never emulated")
    if host.native_bf16:
        return Choice("bf16", "the CPU has native bf16 (" + ", ".join(host.bf16_flags) + ")")
    return Choice("fp32", "the CPU has no native bf16 (no amx_bf16 or avx512_bf16 flag)")
