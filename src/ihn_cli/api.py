"""The Python API: align two images of any size, answers in their own pixels.

>>> from ihn_cli import Aligner
>>> aligner = Aligner.from_pretrained("ihn-1s")
>>> result = aligner.align("src.jpg", "tgt.jpg")
>>> result.tgt_H_src        # (3, 3): source pixel (x, y, 1) -> target pixel, H[2, 2] = 1

Each image is converted to RGB float in [0, 1] and resized on its own to the model's
``S x S`` frame (S = 128); the network's ``tgt_H_src`` in that frame is then re-expressed in the
images' own pixels with :func:`ihn_cli.geometry.model_to_image_H` (pixel centres at integer
coordinates, as OpenCV).

Around the network, the steps of a :class:`ihn_cli.pipeline.Pipeline` (``init``, ``passes``,
``refine``, ``confidence``; see :mod:`ihn_cli.pipeline`). An aligner runs
:data:`ihn_cli.pipeline.DEFAULT` unless told otherwise, the same as ``ihn align``: two network
passes, the full-resolution refinement (:mod:`ihn_cli.fullres`: patch shifts by subpixel NCC and
one robust fit, coarse to fine up to the images' own resolution, kept only when it has enough
support and raises the photometric agreement) and a fast confidence score.
``Aligner(..., pipeline=NETWORK)`` or ``align(..., passes=1, refine="none")`` gives the network alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import confidence as conf
from . import engine as eng
from . import geometry as geo
from . import precision as prec
from . import refine as rf
from .pipeline import CONFIDENCES, DEFAULT, INITS, NETWORK, REFINES, Pipeline
from .errors import EstimateError, IHNError, InputError, ModelError
from .photometric import ncc
from .result import AlignResult, init_info

__all__ = ["AlignResult", "Aligner", "Pipeline", "INITS", "REFINES", "CONFIDENCES"]


PRECISIONS = prec.PRECISIONS


# ----------------------------------------------------------------------------------------------
# helpers


def _check_iters(iters) -> int:
    if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)):
        raise InputError(f"iters must be an integer, not {iters!r}")
    if iters < 1:
        raise InputError("iters must be >= 1")
    return int(iters)


def _read(img, what: str):
    """A path -> the raw image array (read by ``ihn_cli.imageio``); an array is passed through."""
    if isinstance(img, (str, Path)):
        from . import imageio

        return imageio.read_image(img)
    if not isinstance(img, np.ndarray):
        raise InputError(f"the {what} image must be a path or a numpy array, not {type(img).__name__}")
    return img


def _rgb(img: np.ndarray, what: str) -> np.ndarray:
    """An image array -> ``(h, w, 3)`` float32 RGB in [0, 1]; bad arrays -> InputError naming ``what``."""
    from .imageio import MIN_SIZE, to_rgb_float

    try:
        rgb = to_rgb_float(img)
    except InputError as e:
        raise InputError(f"{what}: {e.message}", hint=e.hint) from None
    h, w = rgb.shape[:2]
    if h < MIN_SIZE or w < MIN_SIZE:
        raise InputError(f"{what}: image is too small ({w}x{h}); it must be at least {MIN_SIZE}x{MIN_SIZE}")
    return rgb


def _resize(rgb: np.ndarray, size: int) -> np.ndarray:
    """Resize ``(h, w, 3)`` to ``(size, size, 3)``: area averaging when shrinking, bilinear otherwise."""
    h, w = rgb.shape[:2]
    interp = cv2.INTER_AREA if (w > size or h > size) else cv2.INTER_LINEAR
    return cv2.resize(rgb, (size, size), interpolation=interp)


@dataclass
class _Pair:
    """One pair on its way through :meth:`Aligner._run`.

    Attributes:
        index: its position in the caller's list.
        src, tgt: ``(h, w, 3)`` float32 RGB in [0, 1], at the images' own size.
        src_gray, tgt_gray: ``(h, w)`` float32 gray copies, for the steps around the network (None
            when the pipeline has none).
        pre: the feature start's ``tgt_H_src`` that pre-warps the source, or None.
        init: the result's ``init`` record (see :class:`AlignResult`).
        result: the answer so far, None until the network has answered (or when it failed).
    """

    index: int
    src: np.ndarray
    tgt: np.ndarray
    src_gray: np.ndarray | None = None
    tgt_gray: np.ndarray | None = None
    pre: np.ndarray | None = None
    init: dict = field(default_factory=lambda: init_info("identity"))
    result: AlignResult | None = None

    @property
    def src_wh(self) -> tuple[int, int]:
        return int(self.src.shape[1]), int(self.src.shape[0])

    @property
    def tgt_wh(self) -> tuple[int, int]:
        return int(self.tgt.shape[1]), int(self.tgt.shape[0])


# ----------------------------------------------------------------------------------------------
# the predictor


PASS_NCC_SIDE = 256  # the NCC that accepts or rejects a further pass is computed at this size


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
    """

    def __init__(self, model, config: dict, *, name: str = "custom", device="auto", precision: str = "auto",
                 iters: int | None = None, info: dict | None = None, pipeline: Pipeline = DEFAULT):
        if precision not in PRECISIONS:
            raise ModelError(f"unknown precision '{precision}'", hint="use auto, fp32 or bf16")
        self.config = dict(config)
        if isinstance(model, eng.OnnxEngine):
            if precision == "bf16":
                raise ModelError("the onnx engine computes in fp32", hint="use --precision auto or fp32")
            self.engine = model
        elif getattr(model, "name", None) == "openvino":  # an OpenVinoEngine (its module imports OpenVINO lazily)
            self.engine = model
        else:
            from .torch_engine import TorchEngine

            self.engine = (model if isinstance(model, TorchEngine)
                           else TorchEngine(model, self.config, device=device, precision=precision))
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
                        many: bool = False) -> "Aligner":
        """A registered model (see ``ihn_cli.weights``), verified against the registry's sha256.

        ``engine``: ``auto`` (the onnx engine where onnxruntime and the model's exported graph are
        here and it can do what is asked, openvino for many pairs on a CPU with native bf16, see
        :func:`ihn_cli.engine.choose`; else torch), ``onnx``, ``openvino`` or ``torch``.
        ``many``: the aligner will align many pairs (a batch, a sequence), which ``auto`` weighs
        (:func:`ihn_cli.engine.choose`) and the onnx engine plans its memory for
        (:class:`ihn_cli.engine.OnnxEngine`). The onnx and openvino engines never import torch.

        Raises ModelError for an unknown or untrained name (or an engine that cannot run), WeightsError
        for a bad file.
        """
        from .weights import resolve, resolve_onnx

        _, entry = resolve(name)
        graph = resolve_onnx(name)
        iters_ok = iters is None or (graph is not None and int(iters) == int(graph[1].get("iters", -1)))
        chosen, why = eng.choose(engine, device=device, precision=precision,
                                 onnx_file=None if graph is None else graph[0], iters_ok=iters_ok, many=many)
        if chosen in ("onnx", "openvino"):
            path, onnx_entry = graph
            if chosen == "onnx":
                model = eng.OnnxEngine(path, expected_sha256=onnx_entry.get("sha256"), many=many)
            else:
                from .openvino_engine import OpenVinoEngine

                model = OpenVinoEngine(path, expected_sha256=onnx_entry.get("sha256"), precision=precision)
            info = {"name": name, "config": model.config, "path": str(path), "sha256": onnx_entry.get("sha256"),
                    "meta": entry.get("provenance") or {}}
        else:
            from .torch_engine import resolve_device
            from .weights import load_named

            dev = resolve_device(device)
            model, info = load_named(name, device=dev)
            device = dev
        aligner = cls(model, info["config"], name=name, device=device, precision=precision, iters=iters, info=info,
                      pipeline=pipeline)
        aligner.engine_reason = why
        return aligner

    @classmethod
    def from_file(cls, path, *, device="auto", precision: str = "auto", iters: int | None = None,
                  pipeline: Pipeline = DEFAULT, engine: str = "auto") -> "Aligner":
        """A weights file (e.g. the output of ``ihn train``), or an exported ``.onnx`` graph (``ihn export``).

        A weights file runs on the torch engine (``engine`` ``auto`` or ``torch``), a graph on the
        onnx engine (``auto`` or ``onnx``) or the openvino engine (``openvino``). Raises WeightsError
        for a bad file, ModelError for an engine that cannot run it.
        """
        if str(path).lower().endswith(".onnx"):
            from .weightfiles import check_weights_file

            check_weights_file(path)
            if engine == "torch":
                raise ModelError("an ONNX graph runs on the onnx or openvino engine",
                                 hint="use --engine auto, onnx or openvino")
            runner = "openvino" if engine == "openvino" else "onnx"
            eng.choose(runner, device="cpu" if str(device) == "auto" else device, precision=precision,
                       onnx_file=Path(path), iters_ok=True)  # raises where the engine cannot run
            if runner == "onnx":
                model = eng.OnnxEngine(path)
            else:
                from .openvino_engine import OpenVinoEngine

                model = OpenVinoEngine(path, precision=precision)
            info = {"name": model.meta.get("ihn_name") or Path(path).stem, "config": model.config, "path": str(path),
                    "sha256": None, "meta": {}}
            why = "an ONNX graph"
        else:
            if engine in ("onnx", "openvino"):
                raise ModelError(f"--engine {engine} needs an ONNX graph",
                                 hint="export one with `ihn export --weights FILE`")
            eng.choose(engine, device=device, precision=precision, onnx_file=None)  # an unknown engine raises
            from .torch_engine import resolve_device
            from .weights import load_weights

            device = resolve_device(device)
            model, info = load_weights(path, device=device)
            why = "a weights file" if engine == "auto" else "asked for"
        name = info.get("name") or Path(path).stem
        aligner = cls(model, info["config"], name=name, device=device, precision=precision, iters=iters, info=info,
                      pipeline=pipeline)
        aligner.engine_reason = why
        return aligner

    # ------------------------------------------------------------------------------------------

    def _settings(self, iters, scales) -> tuple[int, int]:
        iters = self.iters if iters is None else _check_iters(iters)
        if scales is None:
            scales = self.max_scales
        elif (isinstance(scales, bool) or not isinstance(scales, (int, np.integer))
              or not 1 <= scales <= self.max_scales):
            raise InputError(f"scales must be between 1 and {self.max_scales} for model '{self.name}'")
        if self.engine.name != "torch" and (iters, scales) != (self.engine.iters, self.engine.scales):
            raise InputError(f"the ONNX graph of '{self.name}' runs {self.engine.iters} iterations and "
                             f"{self.engine.scales} scale(s), not {iters} and {scales}",
                             hint="use --engine torch, or export a graph with those settings (ihn export)")
        return iters, int(scales)

    def _pipeline(self, init, passes, refine, confidence) -> Pipeline:
        """This aligner's pipeline with the steps given (None = this aligner's own)."""
        return self.pipeline.with_(init=init, passes=passes, refine=refine, confidence=confidence)

    def _prepare(self, i: int, src, tgt) -> "_Pair":
        """Two image arrays -> a :class:`_Pair` (RGB float32 in [0, 1]); bad arrays -> InputError."""
        return _Pair(i, _rgb(src, "source"), _rgb(tgt, "target"))

    def _tensor(self, rgb: np.ndarray) -> np.ndarray:
        """``(h, w, 3)`` float32 RGB -> ``(3, S, S)`` float32, the network's input."""
        return np.ascontiguousarray(_resize(rgb, self.image_size).transpose(2, 0, 1), np.float32)

    def _forward(self, src: np.ndarray, tgt: np.ndarray, iters: int, scales: int):
        """``(B, 3, S, S)`` x 2 -> (model-frame H ``(B, 3, 3)`` float64, mask ``(B, h, w)`` or None), by the engine."""
        return self.engine.run(src, tgt, iters, scales)

    def _result(self, H_model, mask, src_wh, tgt_wh, iters, scales, elapsed_ms) -> AlignResult:
        S = self.image_size
        H_model = np.asarray(H_model, np.float64)
        # Checked in the model's frame, where both images are S x S: the network's own answer.
        defect = geo.homography_defect(H_model, (S, S))
        if defect is not None:
            raise EstimateError(f"the network's estimate {geo.DEFECTS[defect]}", hint=f"model '{self.name}'")
        H = geo.model_to_image_H(H_model, src_wh, tgt_wh, (S, S))
        if not np.all(np.isfinite(H)):
            raise EstimateError(f"the network's estimate {geo.DEFECTS['non-finite']}", hint=f"model '{self.name}'")
        if mask is not None:
            m = cv2.resize(np.ascontiguousarray(mask, np.float32), tuple(src_wh), interpolation=cv2.INTER_LINEAR)
            mask = np.clip(m, 0.0, 1.0).astype(np.float32)
        return AlignResult(
            tgt_H_src=H, src_wh=tuple(src_wh), tgt_wh=tuple(tgt_wh), model=self.name, iters=iters, scales=scales,
            elapsed_ms=elapsed_ms, mask=mask, device=self.device, precision=self.precision,
            precision_reason=self.precision_reason, engine=self.engine.name,
        )

    def _initial(self, a_gray: np.ndarray, b_gray: np.ndarray, mode: str):
        """The pre-warp for ``init=mode`` (``features`` or ``auto``): (``tgt_H_src`` from features or None,
        the result's ``init`` dict)."""
        est = rf.feature_init(a_gray, b_gray)
        src_wh, tgt_wh = (a_gray.shape[1], a_gray.shape[0]), (b_gray.shape[1], b_gray.shape[0])
        # Motion in px of a 128 x 128 frame whatever the model's size (the training range is 32 of 128).
        return rf.choose_init(est, mode, src_wh, tgt_wh, 128)

    def _coarse(self, H_model, mask, pre, src_wh, tgt_wh, iters, scales) -> AlignResult:
        """The network's answer for one direction, composed with the pre-warp ``pre`` (or None)."""
        if pre is None:
            return self._result(H_model, mask, src_wh, tgt_wh, iters, scales, 0.0)
        # The network aligned the pre-warped source, which lives in the target's frame.
        res = self._result(H_model, mask, tgt_wh, tgt_wh, iters, scales, 0.0)
        H = geo.compose(res.tgt_H_src, pre)
        if not geo.is_proper(H, src_wh):
            raise EstimateError("the estimate is degenerate after composing with the feature-based start",
                                hint=f"model '{self.name}'")
        if res.mask is not None:  # back from the pre-warped frame to the source's: m(p) = m'(pre p)
            res.mask = cv2.warpPerspective(res.mask, pre, tuple(src_wh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                           borderMode=cv2.BORDER_REPLICATE)
        res.tgt_H_src, res.src_wh = H, tuple(src_wh)
        return res

    def _more_passes(self, pairs: list, tgt_tensors: dict, passes: int, iters, scales) -> None:
        """Passes 2..``passes``: the network again on the source re-warped by the current estimate,
        composed with it. A pass is kept only where it does not lower the photometric agreement
        (NCC on the overlap): repeated passes converge on most pairs but can run away on a few."""
        live = [p for p in pairs if p.result is not None]
        score = {p.index: ncc(p.src_gray, p.tgt_gray, p.result.tgt_H_src, max_side=PASS_NCC_SIDE)[0] for p in live}
        for _ in range(passes - 1):
            if not live:
                return
            srcs = [self._tensor(rf.prewarp(p.src, p.result.tgt_H_src, p.tgt_wh)) for p in live]
            tgts = [tgt_tensors[p.index] for p in live]  # the targets do not change between passes
            H, mask = self._forward(np.stack(srcs), np.stack(tgts), iters, scales)
            kept = []
            for k, p in enumerate(live):
                try:
                    cand = self._coarse(H[k], None if mask is None else mask[k], p.result.tgt_H_src, p.src_wh,
                                        p.tgt_wh, iters, scales)
                except IHNError:
                    continue  # a degenerate pass: keep the previous estimate, stop this pair
                value = ncc(p.src_gray, p.tgt_gray, cand.tgt_H_src, max_side=PASS_NCC_SIDE)[0]
                if value >= score[p.index]:
                    cand.passes = p.result.passes + 1
                    p.result, score[p.index] = cand, value
                    kept.append(p)
            live = kept

    def _pass_from(self, p: "_Pair", tgt_H_src, tgt_tensor: np.ndarray, iters, scales) -> np.ndarray | None:
        """One network pass on ``p``'s source pre-warped by ``tgt_H_src``, composed with it (images'
        own pixels): a start the refinement may try. None where the answer is degenerate."""
        H, _ = self._forward(self._tensor(rf.prewarp(p.src, tgt_H_src, p.tgt_wh))[None], tgt_tensor[None], iters, scales)
        try:
            return self._coarse(H[0], None, tgt_H_src, p.src_wh, p.tgt_wh, iters, scales).tgt_H_src
        except IHNError:
            return None

    def _run(self, pairs: list, iters, scales, pipe: Pipeline, fail) -> dict:
        """Align prepared pairs (one network forward per pass) with the steps of ``pipe``.

        Returns ``{pair.index: AlignResult}`` for the pairs done; a pair's IHNError goes to
        ``fail(index, error)`` instead.
        """
        full = pipe.confidence == "full"
        # Grayscale copies at full size, for the steps around the network (features, refinement, confidence).
        if pipe != NETWORK:
            for p in pairs:
                p.src_gray = cv2.cvtColor(p.src, cv2.COLOR_RGB2GRAY)
                p.tgt_gray = cv2.cvtColor(p.tgt, cv2.COLOR_RGB2GRAY)
        srcs, tgts, tgt_tensors = [], [], {}
        for p in pairs:
            if pipe.init != "identity":
                p.pre, p.init = self._initial(p.src_gray, p.tgt_gray, pipe.init)
            else:
                p.init = init_info("identity")
            srcs.append(self._tensor(p.src if p.pre is None else rf.prewarp(p.src, p.pre, p.tgt_wh)))
            tgt_tensors[p.index] = self._tensor(p.tgt)
            tgts.append(tgt_tensors[p.index])
            if full:  # the backward direction, in the same forward
                srcs.append(self._tensor(p.tgt if p.pre is None else rf.prewarp(p.tgt, geo.invert(p.pre), p.src_wh)))
                tgts.append(self._tensor(p.src))
        H, mask = self._forward(np.stack(srcs), np.stack(tgts), iters, scales)
        step = 2 if full else 1
        for k, p in enumerate(pairs):
            j = k * step
            try:
                p.result = self._coarse(H[j], None if mask is None else mask[j], p.pre, p.src_wh, p.tgt_wh,
                                        iters, scales)
            except IHNError as e:
                fail(p.index, e)
        if pipe.passes > 1:
            self._more_passes(pairs, tgt_tensors, pipe.passes, iters, scales)
        refiner = REFINES[pipe.refine]
        done = {}
        for k, p in enumerate(pairs):
            res = p.result
            if res is None:
                continue
            res.init = p.init
            if refiner is not None:
                r = refiner(p.src_gray, p.tgt_gray, res.tgt_H_src, src_mask=res.mask,  # -mov: moving objects ignored
                            network=lambda H_, p=p: self._pass_from(p, H_, tgt_tensors[p.index], iters, scales))
                res.tgt_H_src, res.refined, res.refine_status, res.refine_detail = (
                    r.tgt_H_src, r.refined, r.status, r.detail)
                stats = getattr(r, "stats", None)  # the full-resolution stage's evidence
                res.refine_stats = stats() if stats is not None else None
            back = None
            if full:
                try:
                    back = self._coarse(H[k * step + 1], None, None if p.pre is None else geo.invert(p.pre), p.tgt_wh,
                                        p.src_wh, iters, scales).tgt_H_src
                except IHNError:
                    back = None  # an unusable backward estimate: the forward one is not trusted (score 0)
            if pipe.confidence != "none":
                evidence = None if res.refine_stats is None else {"status": res.refine_status, **res.refine_stats}
                res.confidence = conf.assess(p.src_gray, p.tgt_gray, res.tgt_H_src, pipe.confidence, src_H_tgt=back,
                                             refine=evidence)
            done[p.index] = res
        return done

    def align(self, src, tgt, *, iters: int | None = None, scales: int | None = None, init: str | None = None,
              refine: str | None = None, confidence: str | None = None, passes: int | None = None) -> AlignResult:
        """Estimate ``tgt_H_src`` between two images.

        Args:
            src, tgt: paths, or numpy arrays of any size and dtype (uint8, uint16, float in [0, 1]),
                gray ``(h, w)``, RGB ``(h, w, 3)`` or RGBA ``(h, w, 4)``.
            iters: iterations per scale (default: the aligner's).
            scales: how many of the model's scales to run (default: all).
            init: ``identity``, ``features`` or ``auto``.
            passes: network passes, 1 to 8. Each further pass runs the network on the source
                re-warped by the estimate so far and composes the answers (coarse to fine: for
                motion beyond the training range); a pass that lowers the NCC is dropped.
            refine: a mode of :data:`ihn_cli.pipeline.REFINES` (``none``, ``ecc``, ``fullres``).
            confidence: ``none``, ``fast`` or ``full``.
            The steps not given are the aligner's ``pipeline``'s (by default
            :data:`ihn_cli.pipeline.DEFAULT`: ``passes=2, refine="fullres", confidence="fast"``, as ``ihn align``).
        Raises:
            InputError for bad images or settings, EstimateError for a non-finite or degenerate estimate.
        """
        iters, scales = self._settings(iters, scales)
        pipe = self._pipeline(init, passes, refine, confidence)
        a, b = _read(src, "source"), _read(tgt, "target")
        t0 = time.perf_counter()
        errors = []
        done = self._run([self._prepare(0, a, b)], iters, scales, pipe, lambda i, e: errors.append(e))
        if errors:
            raise errors[0]
        res = done[0]
        res.elapsed_ms = (time.perf_counter() - t0) * 1000.0
        return res

    def align_batch(self, pairs, *, iters: int | None = None, scales: int | None = None, batch_size: int = 16,
                    on_error: str = "raise", init: str | None = None, refine: str | None = None,
                    confidence: str | None = None, passes: int | None = None) -> list:
        """Align many pairs, one network forward per chunk of ``batch_size`` pairs.

        Args:
            pairs: iterable of ``(src, tgt)``, each a path or an array as in :meth:`align`.
            on_error: ``"raise"`` (the first bad pair raises its IHNError, its index in the hint) or
                ``"return"`` (a bad pair's slot in the answer holds its IHNError instead).
            init, refine, confidence, passes: as in :meth:`align`.
        Returns:
            one :class:`AlignResult` (or IHNError) per pair, in order; the same answers as
            :meth:`align` one pair at a time.
        """
        if on_error not in ("raise", "return"):
            raise ValueError("on_error must be 'raise' or 'return'")
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise InputError("batch_size must be >= 1")
        iters, scales = self._settings(iters, scales)
        pipe = self._pipeline(init, passes, refine, confidence)
        pairs = list(pairs)
        results: list = [None] * len(pairs)

        def fail(i, err: IHNError):
            if on_error == "raise":
                err.hint = f"pair {i}" + (f"; {err.hint}" if err.hint else "")
                raise err
            results[i] = err

        for start in range(0, len(pairs), batch_size):
            idx = range(start, min(start + batch_size, len(pairs)))
            loaded = []
            for i in idx:
                try:
                    s, t = pairs[i]
                    loaded.append((i, _read(s, "source"), _read(t, "target")))
                except IHNError as e:
                    fail(i, e)
            t0 = time.perf_counter()
            prepared = []
            for i, s, t in loaded:
                try:
                    prepared.append(self._prepare(i, s, t))
                except IHNError as e:
                    fail(i, e)
            if not prepared:
                continue
            done = self._run(prepared, iters, scales, pipe, fail)
            for i, res in done.items():
                results[i] = res
            per_pair = (time.perf_counter() - t0) * 1000.0 / len(prepared)
            for i in done:
                results[i].elapsed_ms = per_pair
        return results

    def __repr__(self) -> str:
        return (f"Aligner(model={self.name!r}, engine='{self.engine.name}', device='{self.device}', "
                f"precision='{self.precision}', "
                f"iters={self.iters})")
