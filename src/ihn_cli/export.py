"""ONNX export: the whole network (encoder, correlation volume, every iteration, the 4-point DLT) as one graph.

The graph takes two ``(B, 3, S, S)`` float32 RGB images in [0, 1] (``src``, ``tgt``; S = the
model's ``image_size``, 128; B dynamic) and returns ``H`` ``(B, 3, 3)``, ``tgt_H_src`` in the S x S
frame (the torch model's ``out["H"]``), and for -mov models also ``mask`` ``(B, 1, s, s)``, the last
scale's inlier mask. It runs a fixed number of iterations per scale and all the model's scales.

The file's metadata (``metadata_props``) says what it is: ``ihn_format`` (``ihn-cli-onnx``),
``ihn_name``, ``ihn_config`` (JSON), ``ihn_iters``, ``ihn_scales``, ``ihn_source_sha256`` (of
the weights file it was exported from), ``ihn_version`` (ihn-cli's), and the model's weights:
``ihn_state`` and ``ihn_tensors_sha256`` (:mod:`ihn_cli.graphweights`: the torch engine can load
the model from the graph). The weights are stored as float16 and computed in float32
(:func:`ihn_cli.graphweights.store_float16`: half the file, the same arithmetic).
:func:`read_metadata` reads the metadata back without onnx or torch.

Needs torch and the ``export`` extra (onnx, onnxscript); the file is written atomically.
"""

from __future__ import annotations

import json

from . import __version__
from .errors import ModelError

__all__ = ["FORMAT", "OPSET", "export_onnx", "read_metadata", "checked_metadata"]

FORMAT = "ihn-cli-onnx"
OPSET = 18


def _graph_module(model, iters: int):
    """The model as a module of two tensors -> ``H`` (and ``mask``), the form torch.onnx exports."""
    import torch

    class Graph(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, src, tgt):
            out = self.model(src, tgt, iters=iters)
            if out["mask"] is None:
                return out["H"]
            return out["H"], out["mask"]

    return Graph().eval()


def export_onnx(model, config: dict, path, *, name: str, iters: int | None = None,
                source_sha256: str | None = None, float16_weights: bool = True) -> dict:
    """Write ``model`` as one ONNX graph to ``path``; returns the metadata written (a dict of str;
    but ``ihn_state``, the long list of where each tensor stands).

    Args:
        model: an fp32 :class:`ihn_cli.model.IHN` (on any device; exported from a CPU copy).
        config: its ``build_model`` config.
        name: the model's name, kept in the metadata.
        iters: iterations per scale (default: the config's).
        source_sha256: sha256 of the weights file the model was loaded from (None: not from a file).
        float16_weights: store the weights as float16 (:func:`~ihn_cli.graphweights.store_float16`);
            False keeps them float32 (what int8 quantization starts from).
    Raises:
        ModelError: onnx or onnxscript is missing (the ``export`` extra), or the export failed.
        OutputError: ``path`` cannot be written.
    """
    try:
        import onnx  # noqa: F401  (torch.onnx needs it, and onnxscript)
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ModelError(f"exporting to ONNX needs {e.name}", hint="pip install 'ihn-cli[train]'") from None
    import copy

    import torch

    from .atomic import atomic_write
    from .graphweights import TENSORS_KEY, embed_state, set_metadata, store_float16, strip_debug

    iters = int(iters if iters is not None else config.get("iters", 6))
    S = int(config.get("image_size", 128))
    mov = bool(config.get("mov"))
    cpu = copy.deepcopy(model).float().cpu().eval()
    graph = _graph_module(cpu, iters)
    example = (torch.rand(2, 3, S, S), torch.rand(2, 3, S, S))
    batch = torch.export.Dim("batch", min=1, max=4096)
    outputs = ["H", "mask"] if mov else ["H"]
    try:
        with torch.no_grad():
            program = torch.onnx.export(graph, example, dynamo=True, opset_version=OPSET, input_names=["src", "tgt"],
                                        output_names=outputs, dynamic_shapes=({0: batch}, {0: batch}),
                                        optimize=True, verbose=False)
    except Exception as e:  # torch.export and onnxscript raise many kinds
        raise ModelError(f"ONNX export failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from e
    proto = program.model_proto
    strip_debug(proto)
    meta = {
        "ihn_format": FORMAT,
        "ihn_name": name,
        "ihn_config": json.dumps(config, sort_keys=True),
        "ihn_iters": str(iters),
        "ihn_scales": str(int(config.get("scales", 1))),
        "ihn_source_sha256": source_sha256 or "",
        "ihn_version": __version__,
    }
    set_metadata(proto, meta)
    proto.producer_name, proto.producer_version = "ihn-cli", __version__
    state = cpu.state_dict()
    meta[TENSORS_KEY] = embed_state(proto, state)[TENSORS_KEY]
    if float16_weights:
        meta[TENSORS_KEY] = store_float16(proto, state)[TENSORS_KEY]
    data = proto.SerializeToString()  # one self-contained file (the weights are a few MB)
    with atomic_write(path, "wb") as f:
        f.write(data)
    return meta


def read_metadata(path) -> dict:
    """The ``ihn_*`` metadata of an exported file, read with onnxruntime (no onnx, no torch).

    Raises ModelError when the file is not an ihn-cli ONNX export or cannot be read.
    """
    import onnxruntime as ort

    try:
        inference = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ModelError(f"cannot read ONNX file '{path}': {str(e).splitlines()[0]}") from None
    return checked_metadata(inference.get_modelmeta().custom_metadata_map, path)


def checked_metadata(meta: dict, path) -> dict:
    """The ``ihn_*`` entries of a graph's metadata map, parsed; ModelError when they are missing."""
    if meta.get("ihn_format") != FORMAT:
        raise ModelError(f"'{path}' is not an ihn-cli ONNX export (no ihn_format metadata)")
    try:
        out = dict(meta)
        out["ihn_config"] = json.loads(meta["ihn_config"])
        out["ihn_iters"], out["ihn_scales"] = int(meta["ihn_iters"]), int(meta["ihn_scales"])
    except (KeyError, ValueError) as e:
        raise ModelError(f"'{path}': bad ihn metadata ({type(e).__name__}: {e})") from None
    return out
