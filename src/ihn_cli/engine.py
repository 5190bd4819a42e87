"""Engines: what runs the network. The rest of the aligner (resizing, geometry, passes, init,
refinement, confidence, warping) is numpy and OpenCV whichever engine runs it.

An engine is an :class:`Engine`: ``name`` (``torch``, ``onnx`` or ``openvino``), ``device`` (``cpu``
or ``cuda``), ``precision`` and ``precision_reason``, ``iters`` and ``scales`` (the iterations and
scales it runs by default and at most; ``fixed``: only those), ``config`` (the model's) and one method::

    run(src, tgt, iters, scales) -> (H, mask)

``src``, ``tgt``: ``(B, 3, S, S)`` float32 RGB in [0, 1]; ``H`` ``(B, 3, 3)`` float64
``tgt_H_src`` in the S x S frame; ``mask`` ``(B, s, s)`` float32 (-mov models) or None.

* :class:`OnnxEngine`: an exported graph (``ihn export``) in onnxruntime, fp32. This module
  imports neither torch nor the model package; onnxruntime loads when the engine is made.
* :class:`ihn_cli.openvino_engine.OpenVinoEngine`: the same graph in OpenVINO (the ``openvino``
  extra); on a CPU with native bf16 the network in bf16 and its geometry in fp32, fp32 elsewhere.
* :class:`ihn_cli.torch_engine.TorchEngine`: the PyTorch model (the ``torch`` extra), fp32 or
  bf16, CPU or CUDA; the reference, and the only one that can change the iterations or run fewer scales.

:func:`open_engine` makes the one that :func:`choose` picks for ``--engine auto|onnx|openvino|torch``.
Both read the machine as a :class:`ihn_cli.host.Host`.

The rule for precision and engine. bf16 runs only where the device computes it natively
(:func:`ihn_cli.precision.choose`). Asked for elsewhere, it is fp32 with one warning, on the engine
fp32 is fastest on (``auto``: onnx) or on the engine asked for: the same on every command.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from . import host as hostinfo
from . import precision as prec
from .errors import InputError, ModelError, WeightsError
from .host import Host

__all__ = ["ENGINES", "Engine", "Opened", "OnnxEngine", "open_engine", "choose", "check_settings",
           "onnx_available", "openvino_available", "CPU_CHUNK", "ONNX_CHUNK"]

log = logging.getLogger("ihn_cli")

ENGINES = ("auto", "onnx", "openvino", "torch")

# Pairs per forward on a CPU: larger batches spill the caches and get slower per pair
# (docs/benchmarks.md). A GPU takes the whole batch.
CPU_CHUNK = 4
# Pairs per run of an ONNX graph: in onnxruntime one pair at a time was the fastest per pair.
ONNX_CHUNK = 1


@runtime_checkable
class Engine(Protocol):
    """What runs the network (see the module's docstring)."""

    name: str
    device: str
    precision: str
    precision_reason: str
    iters: int
    scales: int
    fixed: bool
    config: dict

    def run(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int) -> tuple[np.ndarray, np.ndarray | None]:
        ...


@dataclass(frozen=True)
class Opened:
    """What :func:`open_engine` gives: the ``engine``, the model's ``info`` (``name``, ``config``,
    ``path``, ``sha256``, ``meta``) and ``reason``, one line on why this engine."""

    engine: Engine
    info: dict = field(default_factory=dict)
    reason: str = "asked for"


def onnx_available() -> bool:
    """Whether onnxruntime is installed (without importing it)."""
    return hostinfo.detect().has("onnxruntime")


def openvino_available() -> bool:
    """Whether OpenVINO is installed (without importing it)."""
    return hostinfo.detect().has("openvino")


def check_settings(engine: Engine, iters: int, scales: int) -> None:
    """The one check that ``engine`` can run ``iters`` iterations at ``scales`` scales: a graph
    engine (``fixed``) runs only those it was exported with. Raises InputError."""
    if engine.fixed and (iters, scales) != (engine.iters, engine.scales):
        raise InputError(f"the ONNX graph runs {engine.iters} iterations and {engine.scales} scale(s), "
                         f"not {iters} and {scales}",
                         hint="use --engine torch, or export a graph with those settings (ihn export)")


def choose(engine: str, *, device, precision: str, onnx_file: Path | None, iters_ok: bool = True,
           many: bool = False, host: Host | None = None) -> tuple[str, str]:
    """``(engine, reason)``: which engine runs, for ``engine`` ``auto``, ``onnx``, ``openvino`` or ``torch``.

    ``auto`` takes onnx where it can do what is asked: onnxruntime is installed, the model has an
    exported graph (``onnx_file``), the device is the CPU (``auto`` with no GPU here, or ``cpu``),
    no bf16 is asked for that the CPU computes natively (onnxruntime's CPU provider computes in
    fp32; bf16 asked for on a CPU without native bf16 is fp32, see :mod:`ihn_cli.precision`) and
    the iterations are the graph's (``iters_ok``); torch otherwise. bf16 on a CPU with native bf16
    (asked for, or ``auto`` for ``many`` pairs in one process: a batch, a sequence, a benchmark,
    whose start-up is shared by the pairs; docs/benchmarks.md) is faster per pair on a bf16
    engine than onnxruntime in fp32: ``auto`` takes openvino there where OpenVINO is installed,
    else torch. A single pair at ``auto`` starts faster on onnx. Without torch, ``auto`` takes
    onnx wherever the graph can run. ``host``: the machine (None: :func:`ihn_cli.host.detect`).

    Raises:
        InputError: an unknown engine.
        ModelError: an engine asked for where it cannot run (not installed, no graph, CUDA, bf16
            on onnx, other iterations), or no installed engine can run the request, with the reason.
    """
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r}", hint="use " + ", ".join(ENGINES))
    host = host or hostinfo.detect()
    has_torch = host.has("torch")
    if engine == "torch":
        if not has_torch:
            raise hostinfo.missing("torch", "--engine torch")
        return "torch", "asked for"
    dev = "auto" if device is None else str(device)
    on_gpu = dev.startswith("cuda") or (dev == "auto" and engine == "auto" and host.gpu and has_torch)
    graph_blockers = []  # what stops either graph engine
    if onnx_file is None:
        graph_blockers.append(("the model has no exported ONNX graph", "export one with `ihn export`"))
    if on_gpu:
        graph_blockers.append((f"the {'openvino' if engine == 'openvino' else 'onnx'} engine runs on the CPU",
                               "use --device cpu"))
    if not iters_ok:
        graph_blockers.append(("the ONNX graph runs the iterations it was exported with", "use --engine torch, "
                               "or export a graph with those iterations (ihn export --iters K)"))
    if engine == "openvino":
        blockers = ([("OpenVINO is not installed", "pip install 'ihn-cli[openvino]'")] if not host.has("openvino")
                    else []) + graph_blockers
        if blockers:
            why, hint = blockers[0]
            raise ModelError(f"--engine openvino: {why}", hint=hint)
        return "openvino", "asked for"
    native_bf16 = host.native_bf16 and not on_gpu
    asked_bf16 = precision == "bf16" and native_bf16  # elsewhere bf16 asked for is fp32
    blockers = [("onnxruntime is not installed", "pip install onnxruntime")] if not host.has("onnxruntime") else []
    blockers += graph_blockers
    if asked_bf16:
        blockers.append(("the onnx engine computes in fp32", "use --precision auto or fp32"))
    if engine == "onnx":
        if blockers:
            why, hint = blockers[0]
            raise ModelError(f"--engine onnx: {why}", hint=hint)
        return "onnx", "asked for"
    bf16 = asked_bf16 or (many and precision == "auto" and native_bf16)
    why_bf16 = "bf16 asked for" if asked_bf16 else "many pairs"
    if bf16 and not graph_blockers and host.has("openvino"):
        return "openvino", f"{why_bf16} on a CPU with native bf16: OpenVINO in bf16 is the fastest per pair"
    if bf16 and has_torch:
        return "torch", f"{why_bf16} on a CPU with native bf16: torch in bf16 is faster per pair"
    if asked_bf16:
        raise ModelError("bf16 runs on the openvino or torch engine, neither of which is installed",
                         hint="pip install 'ihn-cli[openvino]', or use --precision auto")
    if not blockers:
        return "onnx", "onnxruntime and the model's ONNX graph are here"
    if has_torch:
        return "torch", blockers[0][0]
    raise hostinfo.missing("torch", "the torch engine", because=blockers[0][0])


def _torch_engine(model, config: dict, *, device, precision: str, threads: int | None, host: Host):
    """A :class:`ihn_cli.torch_engine.TorchEngine` of ``model``; ModelError without torch."""
    if not host.has("torch"):
        raise hostinfo.missing("torch", "the torch engine")
    from .torch_engine import TorchEngine

    return TorchEngine(model, config, device=device, precision=precision, threads=threads, host=host)


def _graph_engine(kind: str, path: Path, *, sha256: str | None, precision: str, threads: int | None,
                  many: bool, host: Host):
    """The onnx or openvino engine of the graph at ``path``."""
    if kind == "onnx":
        return OnnxEngine(path, expected_sha256=sha256, precision=precision, threads=threads, many=many, host=host)
    from .openvino_engine import OpenVinoEngine

    return OpenVinoEngine(path, expected_sha256=sha256, precision=precision, threads=threads, host=host)


def _torch_device(device):
    from .torch_engine import resolve_device

    return resolve_device(device)


def open_engine(kind: str = "auto", *, name: str | None = None, path=None, model=None, config: dict | None = None,
                device="auto", precision: str = "auto", iters: int | None = None, many: bool = False,
                threads: int | None = None, host: Host | None = None) -> Opened:
    """The engine for one of: a registered model ``name`` (its exported graph or its weights, both
    verified against the registry's sha256), a file ``path`` (an exported ``.onnx`` graph: onnx or
    openvino, or torch with the weights it carries; a weights file: torch), or a ``model`` (a network
    with the ``ihn_cli.model`` interface and its ``config``, run by torch; or an :class:`Engine`,
    returned as it is).

    Args:
        kind: ``auto``, ``onnx``, ``openvino`` or ``torch`` (see :func:`choose`).
        device: ``auto``, ``cpu`` or ``cuda`` (the torch engine; the graph engines run on the CPU).
        precision: ``auto``, ``fp32`` or ``bf16`` (bf16 where the device has no native bf16: fp32,
            with one logged warning).
        iters: the iterations that will be asked for (None: the model's), which ``auto`` weighs.
        many: many pairs will run (a batch, a sequence, a benchmark), which ``auto`` weighs and the
            onnx engine plans its memory for.
        threads: the engine's CPU threads (None: its runtime's default; torch's are per process).
        host: the machine (None: :func:`ihn_cli.host.detect`).
    Raises:
        InputError: an unknown engine. ModelError: an unknown precision, an unknown or untrained
        name, an engine that cannot run (or is not installed). WeightsError: a bad file.
    """
    if precision not in prec.PRECISIONS:
        raise ModelError(f"unknown precision '{precision}'", hint="use auto, fp32, bf16 or int8")
    asked = precision
    if precision == "int8" and name is None:  # a file or a network: int8 where it is an int8 graph, else fp32
        precision = "fp32"
    if kind not in ENGINES:
        raise InputError(f"unknown engine {kind!r}", hint="use " + ", ".join(ENGINES))
    if sum(x is not None for x in (name, path, model)) != 1:
        raise TypeError("open_engine takes one of name, path or model")
    host = host or hostinfo.detect()
    settings = dict(precision=precision, threads=threads, host=host)
    if model is not None and isinstance(model, Engine):
        _check_precision(model, precision, host)
        return Opened(model, {"name": "custom", "config": model.config})
    if model is not None:
        engine = _torch_engine(model, dict(config or {}), device=device, **settings)
        opened = Opened(engine, {"name": "custom", "config": engine.config}, "a network")
    elif name is not None:
        opened = _open_named(kind, name, device=device, iters=iters, many=many, **settings)
    elif str(path).lower().endswith(".onnx") and kind != "torch":  # torch: the weights the graph carries
        from .weightfiles import check_weights_file

        check_weights_file(path)  # missing, not a regular file, too large: exit 7 like a weights file
        runner = "openvino" if kind == "openvino" else "onnx"
        choose(runner, device="cpu" if str(device) == "auto" else device, precision=precision, onnx_file=Path(path),
               host=host)  # raises where the engine cannot run
        engine = _graph_engine(runner, Path(path), sha256=None, many=many, **settings)
        opened = Opened(engine, {"name": engine.meta.get("ihn_name") or Path(path).stem, "config": engine.config,
                                 "path": str(path), "sha256": None, "meta": {}}, "an ONNX graph")
    else:
        if kind in ("onnx", "openvino"):
            raise ModelError(f"--engine {kind} needs an ONNX graph", hint="export one with `ihn export --weights FILE`")
        if not host.has("torch"):
            raise hostinfo.missing("torch", "a weights file")
        from .weights import load_weights

        net, info = load_weights(path, device=_torch_device(device))
        engine = _torch_engine(net, info["config"], device=device, **settings)
        opened = Opened(engine, {**info, "name": info.get("name") or Path(path).stem},
                        "a weights file" if kind == "auto" else "asked for")
    _warn_precision(opened.engine, precision)
    if asked == "int8" and name is None and opened.engine.precision != "int8":
        log.warning("int8 is not used (not an int8 graph); using fp32")
    return opened


def _open_named(kind: str, name: str, *, device, iters, many, precision, threads, host) -> Opened:
    from .quantize import choose_graph
    from .weights import resolve, resolve_onnx

    _, entry = resolve(name)
    precision, int8_graph = choose_graph(name, precision, engine=kind, device=device, iters=iters, host=host)
    graph = int8_graph or resolve_onnx(name)
    iters_ok = iters is None or (graph is not None and int(iters) == int(graph[1].get("iters", -1)))
    chosen, why = choose(kind, device=device, precision=precision, onnx_file=None if graph is None else graph[0],
                         iters_ok=iters_ok, many=many, host=host)
    if chosen != "torch":
        path, onnx_entry = graph
        engine = _graph_engine(chosen, path, sha256=onnx_entry.get("sha256"), threads=threads, many=many, host=host,
                               precision="auto" if int8_graph else precision)  # an int8 graph says its own
        return Opened(engine, {"name": name, "config": engine.config, "path": str(path),
                               "sha256": onnx_entry.get("sha256"), "meta": entry.get("provenance") or {}}, why)
    from .weights import load_named

    net, info = load_named(name, device=_torch_device(device))
    engine = _torch_engine(net, info["config"], device=device, precision=precision, threads=threads, host=host)
    return Opened(engine, info, why)


def _check_precision(engine: Engine, precision: str, host: Host) -> None:
    """An engine made already, with a precision asked for: the one it runs, or ModelError."""
    if precision == "auto":
        return
    wanted = prec.choose(precision, engine.device, host=host).precision
    if wanted != engine.precision:
        raise ModelError(f"the {engine.name} engine computes in {engine.precision}",
                         hint=f"use --precision auto or {engine.precision}")


def _warn_precision(engine: Engine, precision: str) -> None:
    """The one warning of the rule: bf16 asked for, fp32 run."""
    if precision == "bf16" and engine.precision != "bf16":
        log.warning("%s; using fp32 on the %s engine", engine.precision_reason, engine.name)


class OnnxEngine:
    """An exported graph (:mod:`ihn_cli.export`) in onnxruntime's CPU provider (fp32).

    Args:
        path: the ``.onnx`` file.
        expected_sha256: if given, the file's sha256 must equal it.
        precision: ``auto`` or ``fp32``; ``bf16`` where the CPU has no native bf16 is fp32 too
            (:func:`ihn_cli.precision.choose`), and a ModelError where it has.
        threads: onnxruntime's intra-op threads (None: onnxruntime's default, one per physical core).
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
    fixed = True

    def __init__(self, path, *, expected_sha256: str | None = None, precision: str = "auto",
                 threads: int | None = None, many: bool = False, host: Host | None = None):
        from .runtime import on_thread
        from .weights import check_sha256, sha256_file

        choice = prec.choose(precision, "cpu", host=host or hostinfo.detect(), engine="onnx")
        if choice.precision != "fp32":
            raise ModelError("the onnx engine computes in fp32", hint="use --precision auto or fp32")
        self.precision, self.precision_reason = choice.precision, choice.reason
        self.path = Path(path)
        # The file's sha256 on a thread while onnxruntime loads: reading and hashing release the GIL.
        hashing = on_thread(sha256_file, self.path)
        try:
            import onnxruntime as ort
        except ImportError:
            raise ModelError("the onnx engine needs onnxruntime", hint="pip install onnxruntime") from None
        from .export import checked_metadata
        from .ort_cache import open_session

        try:
            digest = hashing()
        except OSError as e:
            raise WeightsError(f"cannot read ONNX file '{self.path}': {e.strerror or e}") from None
        check_sha256(digest, expected_sha256, "ONNX graph", self.path)
        so = ort.SessionOptions()
        self.threads = threads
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
        if self.meta.get("ihn_precision") == "int8":  # its convolutions in int8 (ihn_cli.quantize)
            self.precision, self.precision_reason = "int8", "an int8 graph (ihn export --precision int8)"
        self.outputs = [o.name for o in self.ort.get_outputs()]

    def run(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` x2 -> (H ``(B, 3, 3)`` float64, mask ``(B, s, s)`` or None), in chunks of ONNX_CHUNK."""
        check_settings(self, iters, scales)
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
