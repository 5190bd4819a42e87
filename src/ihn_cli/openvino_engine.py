"""The openvino engine: an exported graph (``ihn export``, the onnx engine's ``.onnx`` file) in
OpenVINO's CPU runtime, bf16 where the CPU computes it natively (see :mod:`ihn_cli.engine`).

Needs the ``openvino`` extra (``pip install 'ihn-cli[openvino]'``); imports neither torch nor
onnxruntime.

Precision. On a CPU with native bf16 (AMX-BF16 or AVX512-BF16) the network's heavy operations run
in bf16: the convolutions, the matrix products that sum over many terms (the correlation volume,
the GMA's head), the normalisations and the max-pools, each wrapped in explicit conversions in
the graph (:func:`bf16_heavy_ops`). Everything else stays fp32, as on the torch engine: the
coordinates, the 4-point DLT and the projections (3-term products), the lookup's indices and
bilinear blends, the pooled volume. OpenVINO's own bf16 mode (``INFERENCE_PRECISION_HINT`` bf16)
would also run that arithmetic in bf16, which moves the corners by up to a pixel
(docs/benchmarks.md). Elsewhere the whole graph runs in fp32.

Shapes. One compiled model per chunk size (``1 .. CPU_CHUNK`` pairs), made when first needed:
with a static batch the graph's shape arithmetic folds away, which the dynamic-batch graph
cannot do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import engine as eng
from . import precision as prec
from .errors import InputError, ModelError

__all__ = ["OpenVinoEngine", "bf16_heavy_ops", "BF16_OPS", "MIN_BF16_TERMS"]

# The operations that run in bf16 on a CPU with native bf16 (OpenVINO's type names).
BF16_OPS = ("Convolution", "GroupConvolution", "MatMul", "MVN", "MaxPool")
# A matrix product runs in bf16 only when it sums at least this many terms: the volume (256)
# and the GMA's head (128) do; the projections of points by a 3x3 homography (3) stay fp32.
MIN_BF16_TERMS = 16


def bf16_heavy_ops(model) -> int:
    """Convert ``model`` (an ``openvino.Model``, changed in place) so that its :data:`BF16_OPS` run
    in bf16: each fp32 input is converted to bf16 before the op and each output back to fp32 after
    it. Matrix products summing fewer than :data:`MIN_BF16_TERMS` terms are left alone. Returns
    the number of ops converted."""
    import openvino as ov
    import openvino.opset13 as ops

    f32, bf16 = ov.Type.f32, ov.Type.bf16
    n = 0
    for op in model.get_ordered_ops():
        kind = op.get_type_name()
        if kind not in BF16_OPS:
            continue
        if kind == "MatMul":
            a = op.input(0).get_partial_shape()
            terms = a[a.rank.get_length() - (2 if op.get_attributes()["transpose_a"] else 1)]
            if not terms.is_static or terms.get_length() < MIN_BF16_TERMS:
                continue
        consumers = [list(out.get_target_inputs()) for out in op.outputs()]
        for port in op.inputs():
            if port.get_element_type() == f32:
                port.replace_source_output(ops.convert(port.get_source_output(), bf16).output(0))
        op.validate_and_infer_types()
        for out, targets in zip(op.outputs(), consumers):
            back = ops.convert(out, f32).output(0)
            for port in targets:
                port.replace_source_output(back)
        n += 1
    model.validate_nodes_and_infer_types()
    return n


class OpenVinoEngine:
    """An exported graph in OpenVINO's CPU runtime; bf16 heavy ops where the CPU has native bf16.

    Args:
        path: the ``.onnx`` file (an ``ihn export``).
        expected_sha256: if given, the file's sha256 must equal it.
        precision: ``auto`` (bf16 where the CPU computes it natively, else fp32), ``fp32`` or
            ``bf16`` (fp32 where the CPU has no native bf16: OpenVINO does not emulate it).
        threads: inference threads (None: those of :func:`ihn_cli.engine.set_onnx_threads`, else
            OpenVINO's default, one per core).
    Raises:
        ModelError: OpenVINO is missing, or the file cannot be read or is not an ihn-cli export.
        WeightsError: the file's sha256 is not the expected one.
    """

    name = "openvino"
    device = "cpu"

    def __init__(self, path, *, expected_sha256: str | None = None, precision: str = "auto",
                 threads: int | None = None):
        try:
            import openvino as ov
        except ImportError:
            raise ModelError("the openvino engine needs OpenVINO", hint="pip install 'ihn-cli[openvino]'") from None
        from .export import checked_metadata
        from .errors import WeightsError
        from .weights import sha256_file

        self.path = Path(path)
        if expected_sha256 is not None:
            digest = sha256_file(self.path)
            if digest != expected_sha256:
                raise WeightsError(f"'{self.path}' does not match the registry's sha256",
                                   hint=f"expected {expected_sha256[:12]}..., got {digest[:12]}...")
        choice = prec.choose(precision, "cpu")
        if choice.precision == "bf16" and not prec.cpu_bf16_flags():
            choice = prec.Choice("fp32", "the CPU has no native bf16, which OpenVINO needs for bf16")
        self.precision, self.precision_reason = choice.precision, choice.reason
        self.threads = threads if threads is not None else eng._onnx_threads
        self.core = ov.Core()
        try:
            self.graph = self.core.read_model(str(self.path))
        except Exception as e:  # OpenVINO raises its own exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ModelError(f"cannot load ONNX file '{self.path}': {first}") from None
        # The ONNX file's metadata_props, which OpenVINO keeps under "framework".
        info = self.graph.get_rt_info()
        framework = info["framework"] if "framework" in info else {}
        self.meta = checked_metadata({k: v.astype(str) for k, v in framework.items()}, self.path)
        self.config = self.meta["ihn_config"]
        self.iters, self.scales = self.meta["ihn_iters"], self.meta["ihn_scales"]
        self.outputs = [o.get_any_name() for o in self.graph.outputs]
        self._compiled: dict[int, tuple] = {}

    def _request(self, n: int):
        """(compiled model, infer request) for chunks of ``n`` pairs, compiled on first use."""
        if n not in self._compiled:
            import openvino as ov

            graph = self.graph.clone()
            graph.reshape({"src": [n, 3, *self._size()], "tgt": [n, 3, *self._size()]})
            if self.precision == "bf16":
                bf16_heavy_ops(graph)
            # fp32 everywhere else: the bf16 ops above are bf16 in the graph itself.
            config = {"INFERENCE_PRECISION_HINT": ov.Type.f32, "PERFORMANCE_HINT": "LATENCY"}
            if self.threads:
                config["INFERENCE_NUM_THREADS"] = int(self.threads)
            try:
                compiled = self.core.compile_model(graph, "CPU", config)
            except Exception as e:  # OpenVINO raises its own exception types
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ModelError(f"OpenVINO cannot compile '{self.path}': {first}") from None
            self._compiled[n] = (compiled, compiled.create_infer_request())
        return self._compiled[n]

    def _size(self) -> tuple[int, int]:
        S = int(self.config.get("image_size", 128))
        return S, S

    def run(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` x2 -> (H ``(B, 3, 3)`` float64, mask ``(B, s, s)`` or None), in chunks of CPU_CHUNK."""
        if iters != self.iters or scales != self.scales:
            raise InputError(f"the ONNX graph runs {self.iters} iterations and {self.scales} scale(s), "
                             f"not {iters} and {scales}", hint="use --engine torch")
        Hs, masks = [], []
        for i in range(0, len(src), eng.CPU_CHUNK):
            s = np.ascontiguousarray(src[i : i + eng.CPU_CHUNK], np.float32)
            t = np.ascontiguousarray(tgt[i : i + eng.CPU_CHUNK], np.float32)
            compiled, request = self._request(len(s))
            out = request.infer({"src": s, "tgt": t})
            # Copies: the request's output buffers are reused by its next call.
            Hs.append(np.array(out[compiled.output("H")], np.float64))
            if "mask" in self.outputs:
                masks.append(np.array(out[compiled.output("mask")][:, 0], np.float32))
        return np.concatenate(Hs), (np.concatenate(masks) if masks else None)
