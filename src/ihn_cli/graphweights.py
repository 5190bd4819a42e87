"""The weights an exported graph carries: its state dict, read back from the graph's initializers.

An exported fp32 graph (:mod:`ihn_cli.export`) holds every tensor of the model it came from, but
not all under the model's names: the exporter renames some (``val_N``), reshapes some (the
GroupNorm affine parameters) and stores some transposed (the 1x1 heads run as a matrix product).
:func:`embed_state` records, in the graph's metadata, where each state-dict tensor stands:

* ``ihn_state``: JSON ``[[key, initializer, transposed], ...]``, one row per state-dict key:
  the tensor is the initializer's values (transposed first where ``transposed``: a ``(n, m)``
  matrix read as ``(m, n)``), reshaped to the key's shape;
* ``ihn_tensors_sha256``: :func:`ihn_cli.weights.tensors_sha256` of the state dict, checked after
  reading, so a graph gives exactly the tensors it was exported from or nothing.

:func:`store_float16` then stores the weights as float16, each followed by a ``Cast`` to float32:
the file is half the size and the arithmetic stays float32 (the runtimes fold the Casts into
float32 constants when they open the graph). Reading follows those Casts, so the state dict read
back is float32: the weights rounded to float16, which is what ``ihn_tensors_sha256`` checks.

So one file per model serves both engines: onnxruntime runs the graph, and the torch engine (and
``ihn train --init-weights``) builds the model from the same file. Reading parses the protobuf
with ``onnx`` (the ``torch`` extra): data only, nothing in the file is run, and a graph whose
tensors live in other files (ONNX external data) is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import ModelError, WeightsError

__all__ = ["STATE_KEY", "TENSORS_KEY", "state_rows", "embed_state", "store_float16", "load_float32",
           "read_graph_state", "strip_debug", "set_metadata"]

STATE_KEY = "ihn_state"
TENSORS_KEY = "ihn_tensors_sha256"

# store_float16 converts a weight of at least this many elements: a small one saves little, and
# such tensors (scales, offsets) are where a rounding is least diluted.
FLOAT16_MIN_SIZE = 64
# ... read only by ops whose every input is data (never a shape, an index or an axis).
_DATA_OPS = frozenset({"Conv", "ConvTranspose", "MatMul", "Gemm", "Add", "Sub", "Mul", "Div",
                       "InstanceNormalization", "BatchNormalization"})
_FLOAT16_MAX = 65504.0


def _float16_casts(proto, inits: dict) -> dict:
    """``{output: input}`` of the graph's ``Cast(to=FLOAT)`` nodes of a float16 initializer."""
    from onnx import TensorProto

    casts = {}
    for node in proto.graph.node:
        to = [a.i for a in node.attribute if a.name == "to"]
        if (node.op_type == "Cast" and to == [TensorProto.FLOAT] and len(node.input) == 1
                and node.input[0] in inits and inits[node.input[0]].dtype == np.float16):
            casts[node.output[0]] = node.input[0]
    return casts


def _initializers(proto) -> dict:
    """``{name: ndarray}`` of a graph's initializers (its main graph: the exporter puts every weight
    there), and of the float32 values the Casts of float16 ones give (:func:`store_float16`)."""
    from onnx import numpy_helper

    inits = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    for out, name in _float16_casts(proto, inits).items():
        inits.setdefault(out, inits[name].astype(np.float32))
    return inits


def _find(key: str, value: np.ndarray, inits: dict):
    """``(initializer, transposed)`` holding ``value`` exactly, or None. The name the exporter
    keeps (``model.KEY``) first; else any initializer with the same values in the same order; else,
    for a 2-D (or ``(n, m, 1, 1)``) tensor, one holding its transpose."""
    named = inits.get(f"model.{key}")
    if named is not None and named.dtype == value.dtype and np.array_equal(named.reshape(value.shape), value):
        return f"model.{key}", False
    flat = value.reshape(-1)
    candidates = [(n, a) for n, a in inits.items() if a.dtype == value.dtype and a.size == value.size]
    for name, a in candidates:
        if np.array_equal(a.reshape(-1), flat):
            return name, False
    if value.ndim >= 2 and value.size == value.shape[0] * value.shape[1]:
        t = value.reshape(value.shape[0], -1).T.reshape(-1)
        for name, a in candidates:
            if a.ndim == 2 and np.array_equal(a.reshape(-1), t):
                return name, True
    return None


def state_rows(proto, state_dict: dict) -> list:
    """The ``ihn_state`` rows locating each tensor of ``state_dict`` (``{key: torch.Tensor}``) in the
    graph ``proto`` (an ``onnx.ModelProto``). Raises ModelError naming a tensor the graph does not hold."""
    inits = _initializers(proto)
    rows = []
    for key, tensor in state_dict.items():
        found = _find(key, tensor.detach().cpu().numpy(), inits)
        if found is None:
            raise ModelError(f"the exported graph does not hold the tensor '{key}' as it is")
        rows.append([key, found[0], found[1]])
    return rows


def set_metadata(proto, values: dict) -> None:
    """Make ``values`` (str -> str, in order) a graph's whole metadata map (``metadata_props``)."""
    del proto.metadata_props[:]
    for key, value in values.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value


def embed_state(proto, state_dict: dict) -> dict:
    """Record where ``state_dict``'s tensors stand in ``proto`` (its metadata, in place), checked by
    reading them back. Returns the two metadata entries. ModelError where a tensor is not there."""
    from .weights import tensors_sha256

    values = {STATE_KEY: json.dumps(state_rows(proto, state_dict)), TENSORS_KEY: tensors_sha256(state_dict)}
    set_metadata(proto, {**{p.key: p.value for p in proto.metadata_props}, **values})
    back = {k: v.reshape(state_dict[k].shape) for k, v in _state_from(proto, "the exported graph").items()}
    if tensors_sha256(back) != values[TENSORS_KEY]:
        raise ModelError("the exported graph's tensors, read back, are not the model's")
    return values


def _float16_ok(a: np.ndarray) -> bool:
    """Whether float32 ``a`` can be stored as float16: finite, within its range (nothing clipped
    to 65504 or infinity), and no value moved by more than 1/1024 of the largest (a tensor whose
    values sit in float16's subnormal range would lose more)."""
    if not np.isfinite(a).all():
        return False
    top = float(np.abs(a).max())
    if top > _FLOAT16_MAX:
        return False
    return float(np.abs(a.astype(np.float16).astype(np.float32) - a).max()) <= top / 1024


def store_float16(proto, state_dict: dict) -> dict:
    """Store the model's weights in the exported graph ``proto`` as float16, each followed by a
    ``Cast(to=FLOAT)`` node that every former reader reads instead (in place).

    Why: the file is half the size, and nothing else changes: the graph computes in float32 as
    before, on the weights rounded to float16 (a relative change of at most 2**-11), and
    onnxruntime and OpenVINO fold the Casts into float32 constants when they open the graph, so
    it runs as fast.

    Converted: a float32 initializer that ``ihn_state`` names (the model's weights, not the
    exporter's constants: coordinate grids, shapes), of at least :data:`FLOAT16_MIN_SIZE` elements,
    read only by ops that compute on data (Conv, MatMul, Add, Mul, ...), and that float16 holds
    (:func:`_float16_ok`); any other stays float32. A graph already stored so is left as it is.

    Args:
        proto: an ``onnx.ModelProto`` with its ``ihn_state`` rows (:func:`embed_state`).
        state_dict: the model's ``{key: torch.Tensor}`` (for the shapes).
    Returns:
        ``{TENSORS_KEY: ...}``, the checksum of the tensors the graph now holds (also set in its
        metadata): the state dict with the converted tensors rounded to float16.
    Raises:
        ModelError: the graph has no ``ihn_state``, or its tensors read back are not the model's.
    """
    import torch
    from onnx import TensorProto, helper, numpy_helper

    from .weights import tensors_sha256

    meta = {p.key: p.value for p in proto.metadata_props}
    if STATE_KEY not in meta:
        raise ModelError("the graph has no ihn_state rows to store as float16")
    weights = {name for _, name, _ in json.loads(meta[STATE_KEY])}
    readers: dict = {}
    for node in proto.graph.node:
        for x in node.input:
            readers.setdefault(x, set()).add(node.op_type)
    taken = {t.name for t in proto.graph.initializer} | {x for n in proto.graph.node for x in (*n.input, *n.output)}
    casts = []
    for t in proto.graph.initializer:
        read_by = readers.get(t.name)
        if t.name not in weights or t.data_type != TensorProto.FLOAT or not read_by or not read_by <= _DATA_OPS:
            continue
        a = numpy_helper.to_array(t)
        if a.size < FLOAT16_MIN_SIZE or not _float16_ok(a):
            continue
        stored = f"{t.name}.float16"
        while stored in taken:
            stored += "_"
        taken.add(stored)
        casts.append(helper.make_node("Cast", [stored], [t.name], name=f"{stored}.cast", to=TensorProto.FLOAT))
        t.CopyFrom(numpy_helper.from_array(a.astype(np.float16), stored))
    nodes = casts + list(proto.graph.node)  # the Casts first: the graph's nodes stay in topological order
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)

    shapes = {k: v.shape for k, v in state_dict.items()}
    back = {k: v.reshape(shapes[k]) for k, v in _state_from(proto, "the graph").items()}
    for key, t in state_dict.items():
        t = t.detach().cpu()
        if not (torch.equal(back[key], t) or torch.equal(back[key], t.half().float())):
            raise ModelError(f"the graph's tensor '{key}', stored as float16, is not the model's")
    values = {TENSORS_KEY: tensors_sha256(back)}
    set_metadata(proto, {**{p.key: p.value for p in proto.metadata_props}, **values})
    return values


def load_float32(proto) -> bool:
    """Undo :func:`store_float16` in ``proto`` (in place): each float16 weight and its Cast become
    one float32 initializer (the same values) under the Cast's output name, the graph a plain
    float32 one (onnxruntime's quantization reads weights from initializers). Returns whether
    there was any."""
    from onnx import numpy_helper

    inits = {t.name: t for t in proto.graph.initializer}
    casts = _float16_casts(proto, {n: numpy_helper.to_array(t) for n, t in inits.items()})
    if not casts:
        return False
    stored = set(casts.values())
    still_read = {x for n in proto.graph.node if not set(n.output) & set(casts) for x in n.input}
    kept = [t for t in proto.graph.initializer if t.name not in stored or t.name in still_read]
    kept += [numpy_helper.from_array(numpy_helper.to_array(inits[name]).astype(np.float32), out)
             for out, name in casts.items()]
    nodes = [n for n in proto.graph.node if not set(n.output) & set(casts)]
    del proto.graph.initializer[:], proto.graph.node[:]
    proto.graph.initializer.extend(kept)
    proto.graph.node.extend(nodes)
    return True


def strip_debug(proto) -> None:
    """Drop what the exporter records per node for debugging (stack traces, source paths, FX names:
    a fifth of a graph's bytes); nothing the graph computes depends on it."""

    def clean(graph):
        for node in graph.node:
            del node.metadata_props[:]
            node.doc_string = ""
            for attr in node.attribute:
                if attr.HasField("g"):
                    clean(attr.g)
                for sub in attr.graphs:
                    clean(sub)

    clean(proto.graph)


def _state_from(proto, where: str) -> dict:
    """``{key: torch.Tensor}`` from a graph's ``ihn_state`` rows; WeightsError where they do not fit it."""
    import torch

    meta = {p.key: p.value for p in proto.metadata_props}
    if STATE_KEY not in meta:
        raise WeightsError(f"{where} does not carry its weights (no {STATE_KEY} metadata)",
                           hint="use its weights file, or export it again with `ihn export`")
    try:
        rows = json.loads(meta[STATE_KEY])
        rows = [(str(k), str(n), bool(t)) for k, n, t in rows]
    except (ValueError, TypeError) as e:
        raise WeightsError(f"{where} has malformed {STATE_KEY} metadata ({type(e).__name__})") from None
    inits = _initializers(proto)
    state = {}
    for key, name, transposed in rows:
        if name not in inits:
            raise WeightsError(f"{where}: its {STATE_KEY} names '{name}', which it does not hold")
        a = inits[name]
        if transposed:
            if a.ndim != 2:
                raise WeightsError(f"{where}: its {STATE_KEY} reads '{name}' transposed, which is not a matrix")
            a = a.T
        state[key] = torch.from_numpy(np.ascontiguousarray(a).reshape(-1).copy())
    return state


def read_graph_state(data: bytes, path) -> tuple[dict, dict, dict]:
    """A graph's weights from its bytes (already size- and checksum-checked by the caller).

    Returns:
        ``(config, state, meta)``: the ``build_model`` config (``ihn_config``), the state dict as
        flat tensors (each ``(n,)``: the caller reshapes it to the model's shapes and then checks
        ``meta[TENSORS_KEY]``), and the graph's metadata map.
    Raises:
        ModelError: onnx is not installed (the ``torch`` extra).
        WeightsError: not an ONNX graph, tensors in external files, not an ihn-cli export, an int8
        graph, or no (or malformed) ``ihn_state``.
    """
    try:
        import onnx
    except ModuleNotFoundError as e:
        from . import host

        raise host.missing("onnx", "reading the weights of an ONNX graph", "torch") from e
    from .export import checked_metadata

    where = f"ONNX graph '{path}'"
    try:
        proto = onnx.load_model_from_string(data)
    except Exception:  # protobuf raises DecodeError, RuntimeWarning, ... on junk
        raise WeightsError(f"{where} is corrupt or not an ONNX graph") from None
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in proto.graph.initializer):
        raise WeightsError(f"{where} keeps tensors in other files (external data); only self-contained "
                           "graphs are read")
    meta = {p.key: p.value for p in proto.metadata_props}
    try:
        parsed = checked_metadata(meta, Path(path))
    except ModelError as e:
        raise WeightsError(e.message) from None
    if parsed.get("ihn_precision", "fp32") != "fp32":
        raise WeightsError(f"{where} is a {parsed['ihn_precision']} graph: its weights are not the model's",
                           hint="use the model's fp32 graph")
    return parsed["ihn_config"], _state_from(proto, where), meta
