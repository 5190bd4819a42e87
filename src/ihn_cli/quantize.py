"""int8 graphs: an exported fp32 graph (:mod:`ihn_cli.export`) with its convolutions in int8, and when to run one.

The recipe (:data:`RECIPE`), onnxruntime's static quantization:

* the convolutions only (the correlation volume, its lookup, the flow head, the 4-point DLT and
  every other op stay fp32), in QDQ form: onnxruntime fuses each QuantizeLinear / DequantizeLinear
  pair around a Conv into one int8 convolution when it optimises the graph;
* weights int8, one scale per output channel; activations uint8 (U8S8, the form x86's int8 kernels
  take), with a 7-bit range (``reduce_range``: without VNNI the kernels' 16-bit intermediate sums
  saturate on full-range values);
* activation ranges from the 99.99th percentile of their values on calibration pairs made like
  training pairs (:class:`ihn_cli.data.PairSource`, the paper's protocol) from a folder of
  training photos; never calibrate on the photos you evaluate on;
* the convolutions on the images themselves (3 input channels: the encoder's first) stay fp32:
  by measurement the most sensitive layer (quantized, it alone moved the answers several times
  more than all the others together) and a small share of the time.

An fp32 graph whose weights are stored as float16 (:func:`ihn_cli.graphweights.store_float16`)
is quantized from those weights as float32 initializers (:func:`~ihn_cli.graphweights.load_float32`).
The written graph keeps the fp32 graph's ``ihn_*`` metadata and adds ``ihn_precision`` (``int8``),
``ihn_int8_recipe`` (JSON) and ``ihn_fp32_sha256`` (of the graph it was made from); the onnx
engine reports its precision from ``ihn_precision``.

:func:`int8_speed` says whether a CPU runs these graphs faster than fp32 (x86 with AVX2, AVX-VNNI,
AVX512-VNNI or AMX-INT8 flags); :func:`choose_graph` picks the int8 or the fp32 graph of a
registered model for ``--precision``.

Needs onnxruntime and onnx (the ``export`` extra) to quantize; running an int8 graph needs onnxruntime only.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import tempfile
from pathlib import Path

from .errors import InputError, ModelError
from .host import Host

__all__ = ["RECIPE", "INT8_FLAGS", "int8_speed", "quantize_graph", "calibration_reader", "image_convs",
           "resolve_int8", "choose_graph"]

log = logging.getLogger("ihn_cli")

RECIPE = {
    "method": "onnxruntime static quantization",
    "format": "QDQ",
    "ops": ["Conv"],
    "weights": "int8, per output channel",
    "activations": "uint8, 7-bit range (reduce_range)",
    "calibration": "percentile",
    "percentile": 99.99,
    "pairs": 200,
    "seed": 100,
    "fp32": "the convolutions on the images (3 input channels)",
}

# CPU flags whose int8 dot products make onnxruntime's int8 convolutions faster than its fp32 ones.
INT8_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni", "avx2")
# Pairs handed to onnxruntime's calibrator per call: its histograms accumulate, the activations do not.
_CHUNK = 20


def int8_speed(host: Host) -> tuple[bool, str]:
    """``(faster, reason)``: whether ``host``'s CPU runs an int8 graph faster than the fp32 one."""
    if host.cpu_flags is None:
        return False, "the CPU's flags cannot be read here"
    have = [f for f in INT8_FLAGS if f in host.cpu_flags]
    if not have:
        return False, "the CPU has no int8 dot products (no avx2, avx_vnni, avx512_vnni or amx_int8 flag)"
    return True, f"the CPU has int8 dot products ({have[0]})"


def image_convs(model) -> list[str]:
    """Names of the Conv nodes of ``model`` (an ``onnx.ModelProto``) whose weights take 3 input channels."""
    shapes = {t.name: list(t.dims) for t in model.graph.initializer}
    return [n.name for n in model.graph.node
            if n.op_type == "Conv" and len(shapes.get(n.input[1], [])) == 4 and shapes[n.input[1]][1] == 3]


def calibration_reader(folder, n_pairs: int, seed: int, size: int = 128, rho: float = 32.0):
    """A function ``chunk(start, n) -> [{"src": (1,3,S,S), "tgt": ...}, ...]`` of training-like pairs from
    the photos of ``folder`` (InputError where it has none)."""
    from .data import PairOptions, PairSource, load_folder

    images, _ = load_folder(str(folder))
    source = PairSource(images, PairOptions(size=size, rho=rho))

    def chunk(start: int, n: int):
        s, t, _ = source.batch(seed, start, min(n, n_pairs - start))
        return [{"src": s[i : i + 1], "tgt": t[i : i + 1]} for i in range(len(s))]

    return chunk


@contextlib.contextmanager
def _quiet_onnxruntime():
    """onnxruntime's quantization prints to stdout (which holds a command's JSON) and logs advice on the
    root logger: both silenced while it runs."""

    def advice(record):
        return "onnxruntime" not in record.pathname

    root = logging.getLogger()
    root.addFilter(advice)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        root.removeFilter(advice)


def quantize_graph(fp32_path, out_path, calibration_folder, *, pairs: int | None = None,
                   seed: int | None = None, progress=None) -> dict:
    """Write the int8 graph of the fp32 graph ``fp32_path`` to ``out_path`` (atomically), by :data:`RECIPE`.

    ``pairs`` / ``seed``: the calibration pairs (default the recipe's), made from the photos of
    ``calibration_folder``; ``progress(done, total)`` is called after each chunk of them.
    Returns the metadata written (a dict of str). Raises ModelError where onnx is missing or the
    graph is not an ihn-cli export, InputError for a folder without photos.
    """
    try:
        import onnx
        from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                              create_calibrator, quantize_static)
        from onnxruntime.quantization.calibrate import save_tensors_data
    except ImportError as e:
        raise ModelError(f"quantizing a graph needs {e.name}", hint="pip install 'ihn-cli[export]'") from None
    from .atomic import atomic_write
    from .export import checked_metadata
    from .graphweights import STATE_KEY, TENSORS_KEY, load_float32, set_metadata, strip_debug
    from .weights import sha256_file

    recipe = dict(RECIPE, pairs=int(RECIPE["pairs"] if pairs is None else pairs),
                  seed=int(RECIPE["seed"] if seed is None else seed))
    if recipe["pairs"] < 1:
        raise InputError("the calibration needs at least one pair")
    fp32 = onnx.load(str(fp32_path))
    meta = checked_metadata({p.key: p.value for p in fp32.metadata_props}, fp32_path)
    if meta.get("ihn_precision", "fp32") != "fp32":
        raise ModelError(f"'{fp32_path}' is already a {meta['ihn_precision']} graph")
    size = int(meta["ihn_config"].get("image_size", 128))
    chunk = calibration_reader(calibration_folder, recipe["pairs"], recipe["seed"], size=size)

    class Reader(CalibrationDataReader):
        def __init__(self, feeds):
            self.feeds = iter(feeds)

        def get_next(self):
            return next(self.feeds, None)

    with tempfile.TemporaryDirectory(prefix="ihn-int8-") as tmp, _quiet_onnxruntime():
        source = fp32_path
        if load_float32(fp32):  # onnxruntime quantizes weights held as float32 initializers
            source = os.path.join(tmp, "fp32.onnx")
            onnx.save(fp32, source)
        calibrator = create_calibrator(Path(source), recipe["ops"], augmented_model_path=os.path.join(tmp, "a.onnx"),
                                       calibrate_method=CalibrationMethod.Percentile,
                                       extra_options={"percentile": recipe["percentile"], "num_bins": 2048})
        for start in range(0, recipe["pairs"], _CHUNK):
            calibrator.collect_data(Reader(chunk(start, _CHUNK)))
            if progress is not None:
                progress(min(start + _CHUNK, recipe["pairs"]), recipe["pairs"])
        ranges = os.path.join(tmp, "ranges.json")
        save_tensors_data(calibrator.compute_data(), ranges)
        del calibrator
        q_path = os.path.join(tmp, "q.onnx")
        quantize_static(str(source), q_path, None, quant_format=QuantFormat.QDQ, op_types_to_quantize=recipe["ops"],
                        per_channel=True, reduce_range=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, nodes_to_exclude=image_convs(fp32),
                        calibrate_method=CalibrationMethod.Percentile, calibration_cache_path=ranges)
        graph = onnx.load(q_path)
    strip_debug(graph)
    added = {"ihn_precision": "int8", "ihn_int8_recipe": json.dumps(recipe, sort_keys=True),
             "ihn_fp32_sha256": sha256_file(fp32_path)}
    # The fp32 graph's weights rows do not describe quantized tensors: an int8 graph carries no weights.
    written = {p.key: p.value for p in graph.metadata_props
               if p.key.startswith("ihn_") and p.key not in added and p.key not in (STATE_KEY, TENSORS_KEY)}
    written.update(added)
    set_metadata(graph, written)
    with atomic_write(out_path, "wb") as f:
        f.write(graph.SerializeToString())
    return written


def resolve_int8(name: str):
    """``(path, entry)`` of a registered model's int8 graph (its registry entry's ``onnx_int8``:
    ``{"file", "sha256", "source_sha256", "auto", "recipe", ...}``), or None where there is none, or
    where it was made from other weights than the entry's (stale). ModelError for an unknown name."""
    from .registry import resolve_graph

    return resolve_graph(name, "onnx_int8")


def choose_graph(name: str, precision: str, *, engine: str, device, iters: int | None = None,
                 host: Host | None = None):
    """For a registered model and ``--precision``: ``(precision, int8_graph)`` where ``int8_graph`` is
    ``(path, entry)`` of its int8 graph when that is what runs, else None (then ``precision`` is what
    the fp32 choice gets: ``auto`` kept, ``int8`` become ``fp32``).

    ``int8`` runs the int8 graph on the onnx engine where the CPU runs it faster (:func:`int8_speed`);
    elsewhere (or with no int8 graph, another engine, a GPU, other ``iters`` than the graph's) fp32,
    with one warning. ``auto`` takes
    the int8 graph only where the registry marks it ``auto`` (its accuracy measured to hold in the
    default pipeline), the engine is ``auto`` or ``onnx`` on the CPU, the CPU runs int8 faster and
    has no native bf16 (there a bf16 engine is the measured choice).
    """
    if precision not in ("auto", "int8"):
        return precision, None
    from . import host as hostinfo

    host = host or hostinfo.detect()
    graph = resolve_int8(name)
    faster, why = int8_speed(host)
    blockers = []
    if graph is None:
        blockers.append(f"model '{name}' has no int8 graph")
    if engine not in ("auto", "onnx"):
        blockers.append(f"int8 graphs run on the onnx engine, not {engine}")
    if str(device).startswith("cuda") or (str(device) == "auto" and host.gpu):
        blockers.append("int8 graphs run on the CPU")
    if not host.has("onnxruntime"):
        blockers.append("onnxruntime is not installed")
    if graph is not None and iters is not None and int(iters) != int(graph[1].get("iters", -1)):
        blockers.append(f"the int8 graph runs {graph[1].get('iters')} iterations")
    if not faster:
        blockers.append(why)
    if precision == "int8":
        if blockers:
            log.warning("int8 is not used (%s); using fp32", blockers[0])
            return "fp32", None
        return "int8", graph
    if blockers or host.native_bf16 or not graph[1].get("auto"):
        return "auto", None
    return "int8", graph
