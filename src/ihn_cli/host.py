"""What this machine can do, as one value: the CPU's flags, the runtimes installed, a GPU.

The choice of engine and precision (:mod:`ihn_cli.engine`, :mod:`ihn_cli.precision`) reads a
:class:`Host`, never the machine directly, so that a test can hand it any CPU kind::

    Host(cpu_flags=frozenset({"avx2", "fma"}), runtimes=frozenset({"onnxruntime"}))

:func:`detect` gives the machine's own, found once per process (without importing torch,
onnxruntime or OpenVINO). :meth:`Host.probe` finds it again (the tests use it for the real CPU).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Host", "BF16_FLAGS", "EXTRAS", "RUNTIMES", "detect", "missing", "missing_module", "read_cpu_flags"]

# CPU flags (as /proc/cpuinfo spells them) that mean native bf16 arithmetic: x86's AMX and
# AVX512-BF16, ARM's bf16.
BF16_FLAGS = ("amx_bf16", "avx512_bf16", "bf16")
# The runtimes an engine can run on, by their import names.
RUNTIMES = ("onnxruntime", "openvino", "torch")
# The ``ihn-cli`` extra that installs each optional package (onnxruntime is a core dependency).
EXTRAS = {"torch": "torch", "torchvision": "torch", "onnx": "torch", "onnxscript": "train", "openvino": "openvino"}


def missing(package: str, needed_by: str, extra: str | None = None, *, because: str | None = None):
    """The ModelError (exit code 6) for ``needed_by`` without the package ``package``: one line
    naming the extra that installs it (``extra``, else :data:`EXTRAS`'s); ``because``: why it is needed."""
    from .errors import ModelError

    extra = extra or EXTRAS.get(package)
    hint = f"pip install 'ihn-cli[{extra}]'" if extra else f"pip install {package}"
    message = f"{needed_by} needs {package}, which is not installed"
    return ModelError(f"{because}, and {message}" if because else message, hint=hint)


def missing_module(error: ModuleNotFoundError, needed_by: str, extra: str | None = None):
    """:func:`missing` for an ImportError of an optional package (:data:`EXTRAS`), else None."""
    package = (error.name or "").partition(".")[0]
    return missing(package, needed_by, extra) if package in EXTRAS else None


def read_cpu_flags(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> frozenset[str] | None:
    """The CPU's flags from the first ``flags`` (x86) or ``Features`` (ARM) line of ``cpuinfo``, or
    None where there is no readable such line (not Linux)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags") or line.startswith("Features"):
                    return frozenset(line.partition(":")[2].split())
    except OSError:
        return None
    return None


def _gpu_present() -> bool:
    """An NVIDIA GPU appears to be here (the driver's proc file on Linux), without importing torch;
    ``CUDA_VISIBLE_DEVICES`` set empty or to ``-1`` hides it."""
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) in ("", "-1"):
        return False
    return Path("/proc/driver/nvidia/version").exists()


@dataclass(frozen=True)
class Host:
    """A machine's capabilities.

    Attributes:
        cpu_flags: the CPU's flags, or None where they cannot be read (then no native bf16 is assumed).
        runtimes: the installed runtimes among :data:`RUNTIMES`.
        gpu: whether an NVIDIA GPU appears to be here.
    """

    cpu_flags: frozenset[str] | None = None
    runtimes: frozenset[str] = frozenset(RUNTIMES)
    gpu: bool = False

    @property
    def bf16_flags(self) -> tuple[str, ...]:
        """The flags of :data:`BF16_FLAGS` the CPU has (empty where none, or where unknown)."""
        return tuple(f for f in BF16_FLAGS if self.cpu_flags and f in self.cpu_flags)

    @property
    def native_bf16(self) -> bool:
        """Whether the CPU computes bf16 natively (AMX-BF16, AVX512-BF16 or ARM bf16)."""
        return bool(self.bf16_flags)

    def has(self, runtime: str) -> bool:
        """Whether ``runtime`` (``onnxruntime``, ``openvino`` or ``torch``) is installed."""
        return runtime in self.runtimes

    def with_(self, **changes) -> "Host":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def describe(self) -> str:
        """One line: the native-bf16 flags (or their absence), the runtimes, the GPU."""
        if self.cpu_flags is None:
            cpu = "CPU flags unknown"
        elif self.native_bf16:
            cpu = "CPU with native bf16 (" + ", ".join(self.bf16_flags) + ")"
        else:
            cpu = "CPU without native bf16"
        return f"{cpu}; runtimes: {', '.join(sorted(self.runtimes)) or 'none'}; GPU: {'yes' if self.gpu else 'no'}"

    @classmethod
    def probe(cls, cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> "Host":
        """This machine's capabilities, found now (reads ``cpuinfo``; imports no runtime)."""
        runtimes = frozenset(r for r in RUNTIMES if _installed(r))
        return cls(cpu_flags=read_cpu_flags(cpuinfo), runtimes=runtimes, gpu=_gpu_present())


def _installed(module: str) -> bool:
    """Whether ``module`` can be found (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a broken install, or an import hook that refuses it
        return False


@functools.lru_cache(maxsize=1)
def detect() -> Host:
    """This machine's :class:`Host`, found at the first call and kept for the process."""
    return Host.probe()
