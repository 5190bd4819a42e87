"""Engines: what runs the network. The rest of the aligner (resizing, geometry, passes, init,
refinement, confidence, warping) is numpy and OpenCV whichever engine runs it.

An engine has ``name`` (``torch``, ``onnx`` or ``openvino``), ``device`` (``cpu`` or ``cuda``), ``precision``
and ``precision_reason``, ``iters`` and ``scales`` (the iterations and scales it runs by default
and at most) and one method::

    run(src, tgt, iters, scales) -> (H, mask)

``src``, ``tgt``: ``(B, 3, S, S)`` float32 RGB in [0, 1]; ``H`` ``(B, 3, 3)`` float64
``tgt_H_src`` in the S x S frame; ``mask`` ``(B, s, s)`` float32 (-mov models) or None.

* :class:`OnnxEngine`: an exported graph (``ihn export``) in onnxruntime, fp32. This module
  imports neither torch nor the model package; onnxruntime loads when the engine is made.
* :class:`ihn_cli.openvino_engine.OpenVinoEngine`: the same graph in OpenVINO (the ``openvino``
  extra); on a CPU with native bf16 the network in bf16 and its geometry in fp32, fp32 elsewhere.
* :class:`ihn_cli.torch_engine.TorchEngine`: the PyTorch model, fp32 or bf16, CPU or CUDA; the
  reference, and the only one that can change the iterations or run fewer scales.

:func:`choose` picks one for ``--engine auto|onnx|openvino|torch``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InputError, ModelError

__all__ = ["ENGINES", "OnnxEngine", "onnx_available", "openvino_available", "gpu_present", "choose",
           "set_onnx_threads", "CPU_CHUNK", "ONNX_CHUNK"]

ENGINES = ("auto", "onnx", "openvino", "torch")

# Pairs per forward on a CPU: larger batches spill the caches and get slower per pair
# (docs/benchmarks.md). A GPU takes the whole batch.
CPU_CHUNK = 4
# Pairs per run of an ONNX graph: in onnxruntime one pair at a time was the fastest per pair.
ONNX_CHUNK = 1


_onnx_threads: int | None = None


def set_onnx_threads(threads: int | None) -> None:
    """The threads of the onnx and openvino engines made from now on (None: their runtime's default)."""
    global _onnx_threads
    _onnx_threads = threads


def onnx_available() -> bool:
    """Whether onnxruntime can be imported (without importing it)."""
    import importlib.util

    return importlib.util.find_spec("onnxruntime") is not None


def openvino_available() -> bool:
    """Whether OpenVINO can be imported (without importing it)."""
    import importlib.util

    return importlib.util.find_spec("openvino") is not None


def gpu_present() -> bool:
    """Whether an NVIDIA GPU appears to be here, without importing torch (the driver's proc file
    on Linux); ``CUDA_VISIBLE_DEVICES`` set empty or to ``-1`` hides it."""
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) in ("", "-1"):
        return False
    return Path("/proc/driver/nvidia/version").exists()


def choose(engine: str, *, device, precision: str, onnx_file: Path | None, iters_ok: bool = True,
           many: bool = False) -> tuple[str, str]:
    """``(engine, reason)``: which engine runs, for ``engine`` ``auto``, ``onnx``, ``openvino`` or ``torch``.

    ``auto`` takes onnx where it can do what is asked: onnxruntime is installed, the model has an
    exported graph (``onnx_file``), the device is the CPU (``auto`` with no GPU here, or ``cpu``),
    the precision is not bf16 asked for (onnxruntime's CPU provider computes in fp32) and the
    iterations are the graph's (``iters_ok``); torch otherwise. One exception, by measurement:
    for ``many`` pairs in one process (a batch, a sequence, a benchmark) on a CPU that computes
    bf16 natively, a bf16 engine is faster per pair than onnxruntime in fp32 once loaded (its
    start-up is then shared by the pairs; docs/benchmarks.md): ``auto`` takes openvino there
    where OpenVINO is installed, else torch. A single pair starts faster on onnx.

    Raises:
        InputError: an unknown engine.
        ModelError: ``onnx`` or ``openvino`` asked for where it cannot run (no runtime, no graph,
            CUDA, bf16 on onnx, other iterations), with the reason.
    """
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r}", hint="use " + ", ".join(ENGINES))
    if engine == "torch":
        return "torch", "asked for"
    dev = "auto" if device is None else str(device)
    graph_blockers = []  # what stops either graph engine
    if onnx_file is None:
        graph_blockers.append(("the model has no exported ONNX graph", "export one with `ihn export`"))
    if dev.startswith("cuda") or (dev == "auto" and engine == "auto" and gpu_present()):
        graph_blockers.append((f"the {'openvino' if engine == 'openvino' else 'onnx'} engine runs on the CPU",
                               "use --device cpu"))
    if not iters_ok:
        graph_blockers.append(("the ONNX graph runs the iterations it was exported with", "use --engine torch, "
                               "or export a graph with those iterations (ihn export --iters K)"))
    if engine == "openvino":
        blockers = ([("OpenVINO is not installed", "pip install 'ihn-cli[openvino]'")] if not openvino_available()
                    else []) + graph_blockers
        if blockers:
            why, hint = blockers[0]
            raise ModelError(f"--engine openvino: {why}", hint=hint)
        return "openvino", "asked for"
    blockers = [("onnxruntime is not installed", "pip install onnxruntime")] if not onnx_available() else []
    blockers += graph_blockers
    if precision == "bf16":
        blockers.append(("the onnx engine computes in fp32", "use --precision auto or fp32"))
    if engine == "onnx":
        if blockers:
            why, hint = blockers[0]
            raise ModelError(f"--engine onnx: {why}", hint=hint)
        return "onnx", "asked for"
    many_bf16 = False
    if many and precision == "auto" and not dev.startswith("cuda"):
        from .precision import choose as choose_precision

        many_bf16 = choose_precision("auto", "cpu").precision == "bf16"
    if many_bf16 and not graph_blockers and openvino_available():
        return "openvino", "many pairs on a CPU with native bf16: OpenVINO in bf16 is the fastest per pair"
    if blockers:
        return "torch", blockers[0][0]
    if many_bf16:
        return "torch", "many pairs on a CPU with native bf16: torch in bf16 is faster per pair"
    return "onnx", "onnxruntime and the model's ONNX graph are here"


class OnnxEngine:
    """An exported graph (:mod:`ihn_cli.export`) in onnxruntime's CPU provider (fp32).

    Args:
        path: the ``.onnx`` file.
        expected_sha256: if given, the file's sha256 must equal it.
        threads: onnxruntime's intra-op threads (None: :func:`set_onnx_threads`'s, else onnxruntime's
            default, one per physical core).
        many: the engine will run many forwards (a batch, a sequence): onnxruntime then plans the
            activations' memory after the first (its memory pattern), which a single pair's two
            forwards pay for and do not gain from (docs/benchmarks.md).
    ``graph_from`` says whether the InferenceSession opened the graph already optimised for this machine
    (``cached``) or optimised it now (``saved`` in the cache, or ``optimised``): see :mod:`ihn_cli.ort_cache`.
    Raises:
        ModelError: onnxruntime is missing, or the file is not an ihn-cli export.
        WeightsError: the file cannot be read or loaded, or its sha256 is not the expected one.
    """

    name = "onnx"
    device = "cpu"
    precision = "fp32"
    precision_reason = "the onnx engine computes in fp32"

    def __init__(self, path, *, expected_sha256: str | None = None, threads: int | None = None, many: bool = False):
        from .runtime import on_thread
        from .weights import sha256_file

        self.path = Path(path)
        # The file's sha256 on a thread while onnxruntime loads: reading and hashing release the GIL.
        hashing = on_thread(sha256_file, self.path)
        try:
            import onnxruntime as ort
        except ImportError:
            raise ModelError("the onnx engine needs onnxruntime", hint="pip install onnxruntime") from None
        from .errors import WeightsError
        from .export import checked_metadata
        from .ort_cache import open_session

        try:
            digest = hashing()
        except OSError as e:
            raise WeightsError(f"cannot read ONNX file '{self.path}': {e.strerror or e}") from None
        if expected_sha256 is not None and digest != expected_sha256:
            raise WeightsError(f"'{self.path}' does not match the registry's sha256",
                               hint=f"expected {expected_sha256[:12]}..., got {digest[:12]}...")
        so = ort.SessionOptions()
        self.threads = threads if threads is not None else _onnx_threads
        if self.threads:
            so.intra_op_num_threads = int(self.threads)
        # No busy-waiting between calls: the steps around the network (OpenCV) need those cores.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        # The memory pattern's planned block is allocated (fresh pages) at the second run.
        so.enable_mem_pattern = bool(many)
        try:
            # The graph optimised for this CPU once, then reused (ort_cache): most of an InferenceSession's start-up.
            self.ort, self.graph_from = open_session(ort, self.path, digest, so, ["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise WeightsError(f"cannot load ONNX file '{self.path}': {first}") from None
        self.meta = checked_metadata(self.ort.get_modelmeta().custom_metadata_map, self.path)
        from .weightfiles import check_graph_metadata

        check_graph_metadata(self.meta, [i.shape for i in self.ort.get_inputs()], self.path)
        self.config = self.meta["ihn_config"]
        self.iters, self.scales = self.meta["ihn_iters"], self.meta["ihn_scales"]
        self.outputs = [o.name for o in self.ort.get_outputs()]

    def run(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` x2 -> (H ``(B, 3, 3)`` float64, mask ``(B, s, s)`` or None), in chunks of ONNX_CHUNK."""
        if iters != self.iters or scales != self.scales:
            raise InputError(f"the ONNX graph runs {self.iters} iterations and {self.scales} scale(s), "
                             f"not {iters} and {scales}", hint="use --engine torch")
        Hs, masks = [], []
        for i in range(0, len(src), ONNX_CHUNK):
            feed = {"src": np.ascontiguousarray(src[i : i + ONNX_CHUNK], np.float32),
                    "tgt": np.ascontiguousarray(tgt[i : i + ONNX_CHUNK], np.float32)}
            out = dict(zip(self.outputs, self.ort.run(self.outputs, feed)))
            Hs.append(out["H"])
            if "mask" in out:
                masks.append(out["mask"][:, 0])
        H = np.concatenate(Hs).astype(np.float64)
        return H, (np.concatenate(masks) if masks else None)
