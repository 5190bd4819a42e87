"""The Python API: align two images of any size, answers in their own pixels.

>>> from ihn_cli import Aligner
>>> aligner = Aligner.from_pretrained("ihn-1s")
>>> result = aligner.align("src.jpg", "tgt.jpg")
>>> result.tgt_H_src        # (3, 3): source pixel (x, y, 1) -> target pixel, H[2, 2] = 1

An aligner runs a :class:`ihn_cli.pipeline.Pipeline` (:data:`ihn_cli.pipeline.DEFAULT` unless
told otherwise, the same as ``ihn align``): images larger than its ``max_side`` are aligned on
working copies of that long side (:mod:`ihn_cli.pair`), then the stages of :mod:`ihn_cli.stages`
(a feature start where asked, two network passes, the full-resolution refinement of
:mod:`ihn_cli.fullres`, a fast confidence score), and the answer is given between the images' own
frames (pixel centres at integer coordinates, as OpenCV). The network sees each image resized on
its own to the model's ``S x S`` frame (S = 128), its answer re-expressed with
:func:`ihn_cli.geometry.model_to_image_H`. ``Aligner(..., pipeline=NETWORK)`` or
``align(..., passes=1, refine="none")`` gives the network alone.
"""

from __future__ import annotations

import time

import numpy as np

from . import engine as eng
from . import precision as prec
from . import stages
from .errors import IHNError, InputError
from .pair import Image, load_image, prepare_pair
from .pipeline import CONFIDENCES, DEFAULT, INITS, REFINES, Pipeline
from .result import AlignResult

__all__ = ["AlignResult", "Aligner", "Image", "Pipeline", "INITS", "REFINES", "CONFIDENCES"]


PRECISIONS = prec.PRECISIONS


def _check_iters(iters) -> int:
    if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)):
        raise InputError(f"iters must be an integer, not {iters!r}")
    if iters < 1:
        raise InputError("iters must be >= 1")
    return int(iters)


class Aligner:
    """Aligns image pairs with an IHN model.

    Args:
        model: a network with the ``ihn_cli.model`` interface (run by the torch engine), or an
            engine (:class:`ihn_cli.engine.OnnxEngine`, :class:`ihn_cli.openvino_engine.OpenVinoEngine`,
            :class:`ihn_cli.torch_engine.TorchEngine`).
        config: its ``build_model`` config (``image_size``, ``iters``, ``scales``, ``mov``, ...).
        name: the model's name, reported in results.
        device: ``"auto"`` (CUDA if available, else CPU), ``"cpu"`` or ``"cuda"`` (torch engine).
        precision: ``"auto"`` (bf16 where the device computes it natively, else fp32; see
            :mod:`ihn_cli.precision`), ``"fp32"`` or ``"bf16"`` (a bf16 copy of the weights, under
            autocast; falls back to fp32 with a logged warning where the device cannot do bf16 at all).
        iters: default iterations per scale (else the config's ``iters``).
        info: the weights file's info (``ihn_cli.weights.load_weights``), kept as ``self.info``.
        pipeline: the steps around the network that :meth:`align` runs unless told otherwise
            (:data:`ihn_cli.pipeline.DEFAULT`, the same as ``ihn align``'s).
        host: the machine's capabilities (:class:`ihn_cli.host.Host`; None: this machine's).
    """

    def __init__(self, model, config: dict, *, name: str = "custom", device="auto", precision: str = "auto",
                 iters: int | None = None, info: dict | None = None, pipeline: Pipeline = DEFAULT, host=None):
        self.config = dict(config)
        self.engine = eng.open_engine(model=model, config=self.config, device=device, precision=precision,
                                      host=host).engine
        self.device, self.precision, self.precision_reason = (
            self.engine.device, self.engine.precision, self.engine.precision_reason)
        self.name = name
        self.info = info or {}
        self.image_size = int(self.config.get("image_size", 128))
        self.max_scales = int(self.config.get("scales", 1))
        self.iters = _check_iters(iters if iters is not None else self.engine.iters)
        if not isinstance(pipeline, Pipeline):
            raise InputError(f"pipeline must be an ihn_cli.pipeline.Pipeline, not {type(pipeline).__name__}")
        self.pipeline = pipeline
        self.engine_reason = "asked for"

    @property
    def model(self):
        """The torch network (torch engine), else None."""
        return getattr(self.engine, "model", None)

    @classmethod
    def from_pretrained(cls, name: str = "ihn-1s", *, device="auto", precision: str = "auto",
                        iters: int | None = None, pipeline: Pipeline = DEFAULT, engine: str = "auto",
                        many: bool = False, threads: int | None = None, host=None) -> "Aligner":
        """A registered model (see ``ihn_cli.weights``), verified against the registry's sha256.

        ``engine``: ``auto`` (the onnx engine where onnxruntime and the model's exported graph are
        here and it can do what is asked, a bf16 engine for bf16 on a CPU with native bf16, see
        :func:`ihn_cli.engine.choose`; else torch), ``onnx``, ``openvino`` or ``torch``.
        ``many``: the aligner will align many pairs (a batch, a sequence), which ``auto`` weighs
        and the onnx engine plans its memory for. ``threads``: the engine's CPU threads.
        The onnx and openvino engines never import torch. See :func:`ihn_cli.engine.open_engine`.

        Raises ModelError for an unknown or untrained name (or an engine that cannot run), WeightsError
        for a bad file.
        """
        opened = eng.open_engine(engine, name=name, device=device, precision=precision, iters=iters, many=many,
                                 threads=threads, host=host)
        aligner = cls(opened.engine, opened.info["config"], name=name, iters=iters, info=opened.info, pipeline=pipeline)
        aligner.engine_reason = opened.reason
        return aligner

    @classmethod
    def from_file(cls, path, *, device="auto", precision: str = "auto", iters: int | None = None,
                  pipeline: Pipeline = DEFAULT, engine: str = "auto", many: bool = False, threads: int | None = None,
                  host=None) -> "Aligner":
        """A weights file (e.g. the output of ``ihn train``), or an exported ``.onnx`` graph (``ihn export``).

        A weights file runs on the torch engine (``engine`` ``auto`` or ``torch``), a graph on the
        onnx engine (``auto`` or ``onnx``), the openvino engine (``openvino``), or the torch engine
        (``torch``: the weights the graph carries, :mod:`ihn_cli.graphweights`). Raises WeightsError
        for a bad file, ModelError for an engine that cannot run it.
        """
        opened = eng.open_engine(engine, path=path, device=device, precision=precision, iters=iters, many=many,
                                 threads=threads, host=host)
        aligner = cls(opened.engine, opened.info["config"], name=opened.info["name"], iters=iters, info=opened.info,
                      pipeline=pipeline)
        aligner.engine_reason = opened.reason
        return aligner

    # ------------------------------------------------------------------------------------------

    def _settings(self, iters, scales) -> tuple[int, int]:
        iters = self.iters if iters is None else _check_iters(iters)
        if scales is None:
            scales = self.max_scales
        elif (isinstance(scales, bool) or not isinstance(scales, (int, np.integer))
              or not 1 <= scales <= self.max_scales):
            raise InputError(f"scales must be between 1 and {self.max_scales} for model '{self.name}'")
        eng.check_settings(self.engine, iters, int(scales))
        return iters, int(scales)

    def _pipeline(self, init, passes, refine, confidence, max_side) -> Pipeline:
        """This aligner's pipeline with the steps given (None = this aligner's own)."""
        return self.pipeline.with_(init=init, passes=passes, refine=refine, confidence=confidence, max_side=max_side)

    @property
    def network(self) -> stages.Network:
        """The engine seen from the images (:class:`ihn_cli.stages.Network`)."""
        return stages.Network(self.engine, self.name, self.image_size)

    def load(self, img, *, keep_full: bool = False, what: str = "image", max_side: int | None = None) -> Image:
        """An image (path or array) read and reduced as :meth:`align` would
        (:func:`ihn_cli.pair.load_image`, at this aligner's ``max_side`` unless given): load once,
        align many times, or read ahead while something else runs."""
        return load_image(img, max_side or self.pipeline.max_side, keep_full=keep_full, what=what)

    def align(self, src, tgt, *, iters: int | None = None, scales: int | None = None, init: str | None = None,
              refine: str | None = None, confidence: str | None = None, passes: int | None = None,
              max_side: int | None = None) -> AlignResult:
        """Estimate ``tgt_H_src`` between two images.

        Args:
            src, tgt: paths, numpy arrays of any size and dtype (uint8, uint16, float in [0, 1]),
                gray ``(h, w)``, RGB ``(h, w, 3)`` or RGBA ``(h, w, 4)``, or :class:`ihn_cli.pair.Image`.
            iters: iterations per scale (default: the aligner's).
            scales: how many of the model's scales to run (default: all).
            init: ``identity``, ``features`` or ``auto``.
            passes: network passes, 1 to 8. Each further pass runs the network on the source
                re-warped by the estimate so far and composes the answers (coarse to fine: for
                motion beyond the training range); a pass that lowers the NCC is dropped.
            refine: a mode of :data:`ihn_cli.pipeline.REFINES` (``none``, ``ecc``, ``fullres``).
            confidence: ``none``, ``fast`` or ``full``.
            max_side: images with a longer side are aligned on working copies of this long side.
            The steps not given are the aligner's ``pipeline``'s (by default
            :data:`ihn_cli.pipeline.DEFAULT`, as ``ihn align``).
        Returns:
            an :class:`AlignResult` between the images' own frames, whatever the working size.
        Raises:
            InputError for bad images or settings, EstimateError for a non-finite or degenerate estimate.
        """
        iters, scales = self._settings(iters, scales)
        pipe = self._pipeline(init, passes, refine, confidence, max_side)
        a = load_image(src, pipe.max_side, what="source")
        b = load_image(tgt, pipe.max_side, what="target")
        t0 = time.perf_counter()
        errors = []
        done = stages.run(self.network, [prepare_pair(0, a, b)], pipe, iters, scales, lambda i, e: errors.append(e))
        if errors:
            raise errors[0]
        res = done[0]
        res.elapsed_ms = (time.perf_counter() - t0) * 1000.0
        return res

    def align_batch(self, pairs, *, iters: int | None = None, scales: int | None = None, batch_size: int = 16,
                    on_error: str = "raise", init: str | None = None, refine: str | None = None,
                    confidence: str | None = None, passes: int | None = None, max_side: int | None = None) -> list:
        """Align many pairs, one network forward per chunk of ``batch_size`` pairs.

        Args:
            pairs: iterable of ``(src, tgt)``, each a path, an array or an Image as in :meth:`align`.
            on_error: ``"raise"`` (the first bad pair raises its IHNError, its index in the hint) or
                ``"return"`` (a bad pair's slot in the answer holds its IHNError instead).
            init, refine, confidence, passes, max_side: as in :meth:`align`.
        Returns:
            one :class:`AlignResult` (or IHNError) per pair, in order; the same answers as
            :meth:`align` one pair at a time. A pair's ``elapsed_ms`` is its own stages' time plus
            an even share of its chunk's network forwards.
        """
        if on_error not in ("raise", "return"):
            raise ValueError("on_error must be 'raise' or 'return'")
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise InputError("batch_size must be >= 1")
        iters, scales = self._settings(iters, scales)
        pipe = self._pipeline(init, passes, refine, confidence, max_side)
        pairs = list(pairs)
        results: list = [None] * len(pairs)

        def fail(i, err: IHNError):
            if on_error == "raise":
                err.hint = f"pair {i}" + (f"; {err.hint}" if err.hint else "")
                raise err
            results[i] = err

        net = self.network
        for first in range(0, len(pairs), batch_size):
            prepared = []
            for i in range(first, min(first + batch_size, len(pairs))):
                try:
                    s, t = pairs[i]
                    prepared.append(prepare_pair(i, load_image(s, pipe.max_side, what="source"),
                                                 load_image(t, pipe.max_side, what="target")))
                except IHNError as e:
                    fail(i, e)
            if prepared:
                for i, res in stages.run(net, prepared, pipe, iters, scales, fail).items():
                    results[i] = res
        return results

    def __repr__(self) -> str:
        return (f"Aligner(model={self.name!r}, engine='{self.engine.name}', device='{self.device}', "
                f"precision='{self.precision}', "
                f"iters={self.iters})")
