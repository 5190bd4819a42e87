"""The openvino engine: an exported graph (``ihn export``, the onnx engine's ``.onnx`` file) in
OpenVINO's CPU runtime, bf16 where the CPU computes it natively (see :mod:`ihn_cli.engine`).

Needs the ``openvino`` extra (``pip install 'ihn-cli[openvino]'``); imports neither torch nor
onnxruntime.

Precision. On a CPU with native bf16 (AMX-BF16 or AVX512-BF16) the network runs in bf16 and its
geometry in fp32, as on the torch engine, by explicit conversions in the graph
(:func:`bf16_regions`): the encoder, the correlation volume, the gathered samples and the GMA in
bf16; the coordinates, the 4-point DLT, the projections and the lookup's bilinear blends in fp32.
OpenVINO's own bf16 mode (``INFERENCE_PRECISION_HINT`` bf16) would run the geometry in bf16 too,
which moves the corners by up to a pixel (docs/benchmarks.md). Elsewhere the whole graph runs in
fp32.

Shapes. One compiled model per chunk size (``1 .. chunk`` pairs), made when first needed:
with a static batch the graph's shape arithmetic folds away, which the dynamic-batch graph
cannot do, and two of the lookup's ops can be rewritten into faster equivalents
(:func:`faster_lookup`); in bf16, a convolution whose input channels the kernels reorder slowly
gets zero channels (:func:`padded_channels`). Compiled models are kept in OpenVINO's own cache,
in the folder of :mod:`ihn_cli.ort_cache`, so that later processes load them instead of
compiling again.

Chunks. Pairs go through the network ``CPU_CHUNK`` at a time, the threads sharing each chunk,
except a two-scale model on one thread: its 1/2-scale band volume is bound by memory traffic,
which grows with the chunk, and the convolutions' gain from a batch goes to the threads, not to
one, so there it takes one pair at a time (:func:`chunk_size`; docs/benchmarks.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import engine as eng
from . import precision as prec
from .errors import ModelError

__all__ = ["OpenVinoEngine", "bf16_regions", "chunk_size", "faster_lookup", "padded_channels", "BF16_SEEDS",
           "CHANNEL_BLOCK", "FP32_ONLY", "MIN_BF16_TERMS"]

# Where bf16 starts: the float inputs of these are converted to bf16 (OpenVINO's type names).
BF16_SEEDS = ("Convolution", "GroupConvolution", "MatMul")
# A matrix product starts bf16 only when it sums at least this many terms and gives at least this
# many columns (an AMX tile's width): the correlation volume (256 terms, a column per target
# position) and the band volume's pooling (64, 16) do; the projections of points by a 3x3
# homography (3 terms) do not, nor the GMA's head (128 terms, 2 columns: in bf16 no faster, and its
# output, the corners' update, would keep ~3 significant digits).
MIN_BF16_TERMS = 16
# Never bf16, whatever their inputs: rounding positions to pixels, gathers at positions, resampling.
FP32_ONLY = ("Floor", "Ceiling", "Round", "GatherND", "ScatterND", "ScatterElementsUpdate", "GridSample",
             "Interpolate", "ShapeOf", "Result")


def _terms(matmul) -> int:
    """The number of terms a MatMul sums over (0 where unknown)."""
    a = matmul.input(0).get_partial_shape()
    dim = a[a.rank.get_length() - (2 if matmul.get_attributes()["transpose_a"] else 1)]
    return dim.get_length() if dim.is_static else 0


def _columns(matmul) -> int:
    """The number of columns a MatMul gives (0 where unknown)."""
    b = matmul.input(1).get_partial_shape()
    dim = b[b.rank.get_length() - (2 if matmul.get_attributes()["transpose_b"] else 1)]
    return dim.get_length() if dim.is_static else 0


def faster_lookup(model) -> int:
    """Rewrite two of the lookup's ops of ``model`` (changed in place) into forms OpenVINO's CPU
    plugin runs with vectorised kernels, the same values: each row gather
    (``GatherElements`` on axis 1 of a 2-D tensor, which runs a reference kernel) as ``Gather``
    with one batch dimension; the pooling of the volume's many single-channel maps
    (``(N, 1, H, W)``) as one pooling of an ``N``-channel map. Returns the number of ops rewritten."""
    import numpy as np
    import openvino.opset13 as ops

    def shape(values):
        return ops.constant(np.array(values, np.int64))

    n = 0
    for op in model.get_ordered_ops():
        kind = op.get_type_name()
        if kind not in ("GatherElements", "AvgPool"):
            continue
        x = op.input_value(0)
        if kind == "GatherElements" and op.get_attributes()["axis"] == 1 and x.get_partial_shape().rank.get_length() == 2:
            new = ops.gather(x, op.input_value(1), ops.constant(np.int64(1)), 1)
        elif kind == "AvgPool" and x.get_partial_shape().is_static and x.get_partial_shape()[1].get_length() == 1:
            N, _, H, W = (d.get_length() for d in x.get_partial_shape())
            a = op.get_attributes()
            pooled = ops.avg_pool(ops.reshape(x, shape([1, N, H, W]), False), a["strides"], a["pads_begin"],
                                  a["pads_end"], a["kernel"], a["exclude-pad"], a["rounding_type"], a["auto_pad"])
            new = ops.reshape(pooled, shape([d.get_length() for d in op.get_output_partial_shape(0)]), False)
        else:
            continue
        for port in list(op.output(0).get_target_inputs()):
            port.replace_source_output(new.output(0))
        n += 1
    model.validate_nodes_and_infer_types()
    return n


#: A bf16 convolution whose input channels are a multiple of 4 but not of this reorders its input
#: into its kernel's layout on a slow path (the motion encoder's 164 channels; docs/benchmarks.md).
CHANNEL_BLOCK = 16


def padded_channels(model) -> int:
    """Give each bf16 convolution of ``model`` (changed in place) whose input has a multiple of 4
    but not of :data:`CHANNEL_BLOCK` channels zero channels up to the next multiple, and its
    weights zero input channels to match: the same sums (each added term is an exact zero; a
    kernel may add the others in another order), without the slow reorder. Returns the number
    of convolutions padded."""
    import numpy as np
    import openvino as ov
    import openvino.opset13 as ops

    def zeros(shape, like):
        return ops.convert(ops.constant(np.zeros(shape, np.float32)), like.get_element_type())

    n = 0
    for op in model.get_ordered_ops():
        if op.get_type_name() != "Convolution":
            continue
        x, w = op.input_value(0), op.input_value(1)
        if x.get_element_type() != ov.Type.bf16 or not (x.get_partial_shape().is_static
                                                        and w.get_partial_shape().is_static):
            continue
        (B, C, H, W), (O, _, kh, kw) = x.get_shape(), w.get_shape()
        if C % 4 or not C % CHANNEL_BLOCK:
            continue
        extra = -C % CHANNEL_BLOCK
        op.input(0).replace_source_output(ops.concat([x, zeros([B, extra, H, W], x)], 1).output(0))
        op.input(1).replace_source_output(ops.concat([w, zeros([O, extra, kh, kw], w)], 1).output(0))
        n += 1
    model.validate_nodes_and_infer_types()
    return n


def bf16_regions(model) -> int:
    """Make ``model`` (an ``openvino.Model``, changed in place) compute its network in bf16 and its
    geometry in fp32, by explicit conversions; returns the number of ops that now run in bf16.

    Walking the ops in order: a :data:`BF16_SEEDS` op (matrix products of at least
    :data:`MIN_BF16_TERMS` terms and columns) takes its float inputs in bf16; any other op (but a
    smaller matrix product) whose float inputs are all bf16 or constants stays in bf16 (biases, norms, ReLUs, pools, reshapes, the volume's
    layout); an op with an fp32 input that is not a constant, or one of :data:`FP32_ONLY`, gets
    its bf16 inputs converted to fp32. So the coordinates, the 4-point DLT, the projections and
    the lookup's blends stay fp32 (their inputs come from fp32 positions), while the volume and
    the gathered samples are bf16, as on the torch engine. The outputs are fp32.
    """
    import openvino as ov
    import openvino.opset13 as ops
    from openvino.passes import ConstantFolding, Manager

    f32, bf16 = ov.Type.f32, ov.Type.bf16
    folding = Manager()
    folding.register_pass(ConstantFolding())  # biases and scales as plain constants
    folding.run_passes(model)

    def convert(port, to):
        port.replace_source_output(ops.convert(port.get_source_output(), to).output(0))

    n = 0
    for op in model.get_ordered_ops():
        kind = op.get_type_name()
        floats = [p for p in op.inputs() if p.get_element_type() in (f32, bf16)]
        low = [p for p in floats if p.get_element_type() == bf16]
        seed = kind in BF16_SEEDS and (kind != "MatMul" or min(_terms(op), _columns(op)) >= MIN_BF16_TERMS)
        fp32_only = kind in FP32_ONLY or kind == "MatMul"  # a MatMul that is not a seed: fp32
        if seed or (not fp32_only and low and all(
                p.get_element_type() == bf16 or p.get_source_output().get_node().get_type_name() == "Constant"
                for p in floats)):
            for p in floats:
                if p.get_element_type() == f32:
                    convert(p, bf16)
            n += 1
        else:
            for p in low:
                convert(p, f32)
            if not low:
                continue
        op.validate_and_infer_types()
    model.validate_nodes_and_infer_types()
    return n


def chunk_size(scales: int, threads: int | None) -> int:
    """Pairs per forward for a model of ``scales`` scales on ``threads`` threads (None: OpenVINO's
    default, one per core): 1 for a two-scale model on one thread, else ``CPU_CHUNK``."""
    one_thread = threads == 1 or (threads is None and _cores() == 1)
    return 1 if scales > 1 and one_thread else eng.CPU_CHUNK


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class OpenVinoEngine:
    """An exported graph in OpenVINO's CPU runtime; bf16 heavy ops where the CPU has native bf16.

    Args:
        path: the ``.onnx`` file (an ``ihn export``).
        expected_sha256: if given, the file's sha256 must equal it.
        precision: ``auto`` (bf16 where the CPU computes it natively, else fp32), ``fp32`` or
            ``bf16`` (fp32 where the CPU has no native bf16: OpenVINO does not emulate it).
        threads: inference threads (None: OpenVINO's default, one per core).
        host: the machine's capabilities (:class:`ihn_cli.host.Host`; None: :func:`ihn_cli.host.detect`).
    Raises:
        ModelError: OpenVINO is missing, or the file cannot be read or is not an ihn-cli export.
        WeightsError: the file's sha256 is not the expected one.
    """

    name = "openvino"
    device = "cpu"
    fixed = True

    def __init__(self, path, *, expected_sha256: str | None = None, precision: str = "auto",
                 threads: int | None = None, host=None):
        try:
            import openvino as ov
        except ImportError:
            raise ModelError("the openvino engine needs OpenVINO", hint="pip install 'ihn-cli[openvino]'") from None
        from . import host as hostinfo
        from .export import checked_metadata
        from .weights import check_sha256, sha256_file

        self.path = Path(path)
        if expected_sha256 is not None:
            try:
                digest = sha256_file(self.path)
            except OSError as e:
                raise ModelError(f"cannot read ONNX file '{self.path}': {e.strerror or e}") from None
            check_sha256(digest, expected_sha256, "ONNX graph", self.path)
        # bf16 where the CPU has native bf16 (OpenVINO does not emulate it), else fp32.
        choice = prec.choose(precision, "cpu", host=host or hostinfo.detect())
        self.precision, self.precision_reason = choice.precision, choice.reason
        self.threads = threads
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
            faster_lookup(graph)
            if self.precision == "bf16":
                bf16_regions(graph)
                padded_channels(graph)
            # The hint fp32: the bf16 parts are bf16 in the graph itself, the rest must stay fp32.
            config = {"INFERENCE_PRECISION_HINT": ov.Type.f32, "PERFORMANCE_HINT": "LATENCY"}
            if self.threads:
                config["INFERENCE_NUM_THREADS"] = int(self.threads)
            compiled = self._compile(graph, config)
            self._compiled[n] = (compiled, compiled.create_infer_request())
        return self._compiled[n]

    def _compile(self, graph, config: dict):
        """``graph`` compiled for the CPU, through OpenVINO's cache of compiled models where it can
        be written (:func:`ihn_cli.ort_cache.cache_dir` ``/openvino``): OpenVINO keys each entry by
        the graph, the configuration and the CPU, and compiles again where an entry does not load.
        A folder that cannot be written only costs the compilation."""
        from .ort_cache import cache_dir

        folder = cache_dir()
        tries = ([{**config, "CACHE_DIR": str(folder / "openvino")}] if folder is not None else []) + [config]
        for i, options in enumerate(tries):
            try:
                return self.core.compile_model(graph, "CPU", options)
            except Exception as e:  # OpenVINO raises its own exception types
                if i + 1 < len(tries):
                    continue
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ModelError(f"OpenVINO cannot compile '{self.path}': {first}") from None

    def _size(self) -> tuple[int, int]:
        S = int(self.config.get("image_size", 128))
        return S, S

    def run(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` x2 -> (H ``(B, 3, 3)`` float64, mask ``(B, s, s)`` or None), in chunks of
        :func:`chunk_size`."""
        eng.check_settings(self, iters, scales)
        Hs, masks = [], []
        n = chunk_size(self.scales, self.threads)
        for i in range(0, len(src), n):
            s = np.ascontiguousarray(src[i : i + n], np.float32)
            t = np.ascontiguousarray(tgt[i : i + n], np.float32)
            compiled, request = self._request(len(s))
            out = request.infer({"src": s, "tgt": t})
            # Copies: the request's output buffers are reused by its next call.
            Hs.append(np.array(out[compiled.output("H")], np.float64))
            if "mask" in self.outputs:
                masks.append(np.array(out[compiled.output("mask")][:, 0], np.float32))
        return np.concatenate(Hs), (np.concatenate(masks) if masks else None)
