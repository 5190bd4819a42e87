"""Methods (IHN aligners and baselines) by name, and scoring them on the same pairs."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from .. import confidence as conf
from ..errors import EstimateError, IHNError, InputError, ModelError
from ..pipeline import DEFAULT, MAX_PASSES, NETWORK, REFINES, Pipeline
from .baselines import BASELINE_LABELS, BASELINES
from .metrics import corner_errors, point_errors, summarize
from .pairs import PairSet

__all__ = ["BASE_PIPELINE", "METHOD_SUFFIXES", "Method", "resolve_method", "resolve_methods", "run_method", "evaluate_methods"]


@dataclass
class Method:
    """A method to evaluate: an IHN aligner and the steps around it, or a baseline function.

    Attributes:
        spec: as given (``ihn-1s``, ``ihn-1s+p2+ecc``, ``ihn:PATH``, ``sift``, ``orb``, ``magsac``).
        label: the name in tables and plots.
        aligner: the :class:`ihn_cli.api.Aligner` of an IHN method, else None.
        estimate: a baseline's function, else None.
        pipeline: what runs around the network (IHN methods; the confidence is never computed,
            it does not change the answer), else None.
    """

    spec: str
    label: str
    aligner: object = None
    estimate: Callable | None = None
    pipeline: Pipeline | None = None

    @property
    def kind(self) -> str:
        return "ihn" if self.aligner is not None else "baseline"

    @property
    def options(self) -> dict:
        """Keyword options of ``Aligner.align_batch`` for the pipeline (``{}`` for a baseline)."""
        return {} if self.pipeline is None else self.pipeline.as_dict()


#: What a bare model name runs in a comparison: the network alone (one pass).
BASE_PIPELINE = NETWORK.with_(confidence="none")
#: IHN method suffixes, applied left to right on :data:`BASE_PIPELINE`: ``+p2`` two network passes,
#: ``+ecc`` (each refinement mode of :data:`ihn_cli.pipeline.REFINES`) refinement, ``+features`` /
#: ``+auto`` the ``--init`` modes, ``+default`` what ``ihn align`` runs (:data:`ihn_cli.pipeline.DEFAULT`).
METHOD_SUFFIXES = {
    **{mode: {"refine": mode} for mode in REFINES if mode != "none"},
    "features": {"init": "features"},
    "auto": {"init": "auto"},
    **{f"p{n}": {"passes": n} for n in range(1, MAX_PASSES + 1)},
    "default": {k: v for k, v in DEFAULT.as_dict().items() if k != "confidence"},
}


def resolve_method(spec: str, *, device="auto", precision: str = "auto", iters: int | None = None,
                   engine: str = "auto", threads: int | None = None) -> Method:
    """A method from its name: a baseline (``sift``, ``orb``, ``magsac``), a registered model
    (``ihn-1s``, ... see ``ihn models``: the network alone) or ``ihn:PATH`` (a weights file); an IHN
    method may end in suffixes (:data:`METHOD_SUFFIXES`): ``+ecc`` (refine with ECC), ``+features``
    or ``+auto`` (the ``--init`` modes), ``+p2`` .. ``+p8`` (network passes), ``+default`` (``ihn
    align``'s steps), e.g. ``ihn-1s+ecc``, ``ihn-1s+p2+ecc``.

    Raises:
        ModelError: an unknown name, or a registered model without trained weights.
        WeightsError: a bad weights file.
    """

    from ..api import Aligner

    spec = spec.strip()
    if spec in BASELINES:
        return Method(spec, BASELINE_LABELS[spec], estimate=BASELINES[spec])
    base, suffixes = spec, []
    while "+" in base and base.rsplit("+", 1)[1] in METHOD_SUFFIXES:
        base, suffix = base.rsplit("+", 1)
        suffixes.insert(0, suffix)
    if suffixes:
        method = resolve_method(base, device=device, precision=precision, iters=iters, engine=engine, threads=threads)
        if method.aligner is None:
            raise ModelError(f"'{spec}': the suffixes +ecc, +features, +auto, +pN, +default apply to IHN methods only")
        pipeline = method.pipeline
        for suffix in suffixes:
            pipeline = pipeline.with_(**METHOD_SUFFIXES[suffix])
        return Method(spec, f"{method.label}+{'+'.join(suffixes)}", aligner=method.aligner, pipeline=pipeline)
    if spec.startswith("ihn:"):
        path = spec[len("ihn:"):]
        if not path:
            raise ModelError("method 'ihn:' needs a weights file: ihn:PATH")
        aligner = Aligner.from_file(path, device=device, precision=precision, iters=iters, engine=engine,
                                    threads=threads)
        return Method(spec, Path(path).stem, aligner=aligner, pipeline=BASE_PIPELINE)
    from ..weights import list_models

    if spec not in list_models():
        raise ModelError(f"unknown method '{spec}'", hint=_methods_hint())
    try:
        aligner = Aligner.from_pretrained(spec, device=device, precision=precision, iters=iters, engine=engine,
                                          many=True, threads=threads)
    except ModelError as e:
        if "no trained weights" not in e.message:
            raise
        raise ModelError(e.message, hint="train it with `ihn train`, or name a weights file: ihn:PATH") from None
    return Method(spec, spec, aligner=aligner, pipeline=BASE_PIPELINE)


def _methods_hint() -> str:
    try:
        from ..weights import list_models

        models = ", ".join(list_models())
    except IHNError:
        models = "see `ihn models`"
    return f"methods: {', '.join(BASELINES)}, a model ({models}) or ihn:WEIGHTS_FILE"


def resolve_methods(text: str, **kw) -> list[Method]:
    """Comma-separated method names -> methods (see :func:`resolve_method`), in order.

    Raises InputError for an empty list or a name given twice, and what :func:`resolve_method` raises.
    """
    specs = [s.strip() for s in text.split(",")]
    if not any(specs):
        raise InputError("no methods given", hint=_methods_hint())
    if not all(specs):
        raise InputError(f"empty method name in '{text}'")
    dup = sorted({s for s in specs if specs.count(s) > 1})
    if dup:
        raise InputError(f"method '{dup[0]}' given twice")
    return [resolve_method(s, **kw) for s in specs]


def _estimate_once(method: Method, src, tgt, iters) -> None:
    try:
        if method.aligner is not None:
            method.aligner.align_batch([(src, tgt)], iters=iters, on_error="return", **method.options)
        else:
            method.estimate(src, tgt)
    except cv2.error:
        pass


def run_method(method: Method, pairs: PairSet, *, iters: int | None = None, batch_size: int = 1,
               progress: Callable[[int], None] | None = None, warmup: bool = True, evidence: list | None = None):
    """Estimate every pair of ``pairs`` with ``method``.

    Args:
        iters: network iterations (IHN only; default the aligner's).
        batch_size: pairs per network forward (IHN only).
        progress: called with the number of pairs just finished.
        warmup: estimate the first pair once, untimed, before the timed run.
        evidence: a list that receives, per pair of an IHN method, what the refinement said of its
            answer (``refine`` of :func:`ihn_cli.confidence.assess`; None: nothing, or a failure).
    Returns:
        ``(H (N, 3, 3) float64 with failures as the identity, failed (N,) bool, seconds)``:
        ``seconds`` is the wall time of the estimates alone (IHN: preprocessing, network and
        conversion of each chunk; baselines: gray conversion, features, matching, fit).
    Raises:
        InputError for an image the network cannot take (anything but EstimateError).
    """
    n = len(pairs)
    H = np.tile(np.eye(3), (n, 1, 1))
    failed = np.zeros(n, bool)
    seconds = 0.0
    if warmup and n:
        # One untimed estimate first, so that one-time costs (allocator, oneDNN kernels) stay out of ms/pair.
        _estimate_once(method, pairs.src[0], pairs.tgt[0], iters)
    if method.aligner is not None:
        for start in range(0, n, batch_size):
            idx = list(range(start, min(start + batch_size, n)))
            chunk = [(pairs.src[i], pairs.tgt[i]) for i in idx]
            t0 = time.perf_counter()
            results = method.aligner.align_batch(chunk, iters=iters, batch_size=len(chunk), on_error="return",
                                                 **method.options)
            seconds += time.perf_counter() - t0
            for i, r in zip(idx, results):
                if isinstance(r, EstimateError):
                    failed[i] = True
                elif isinstance(r, IHNError):
                    raise type(r)(f"{pairs.names[i]}: {r.message}", hint=r.hint)
                else:
                    H[i] = r.tgt_H_src
                if evidence is not None:
                    stats = None if failed[i] else getattr(r, "refine_stats", None)
                    evidence.append(None if stats is None else {"status": r.refine_status, **stats})
            if progress:
                progress(len(idx))
    else:
        for i in range(n):
            t0 = time.perf_counter()
            try:
                est = method.estimate(pairs.src[i], pairs.tgt[i])
            except cv2.error:  # OpenCV gave up on this pair: a failure like any other
                est = None
            seconds += time.perf_counter() - t0
            if est is None:
                failed[i] = True
            else:
                H[i] = est
            if progress:
                progress(1)
    return H, failed, seconds


def evaluate_methods(methods: Sequence[Method], pairs: PairSet, *, iters: int | None = None, batch_size: int = 1,
                     progress_factory: Callable | None = None) -> list[dict]:
    """Run and score every method on the same pairs.

    Args:
        progress_factory: ``(method) -> callback(n_done)`` for a progress display, or None.
    Returns:
        one dict per method: ``{"method", "label", "kind", "pipeline", **summarize(...), "ace":
        [per-pair error]}`` (the error: the ACE, or the point error where ``pairs`` has points) (``pipeline``: :meth:`ihn_cli.pipeline.Pipeline.describe` of an IHN method,
        None for a baseline; plus ``"batch_size"``, ``"iters"``, and per pair ``"score"`` and
        ``"status"`` for IHN methods: what ``ihn align`` would report of that answer, measured after
        the timed run; None for a failure).
    """
    out = []
    wh = pairs.src_wh
    for m in methods:
        cb = progress_factory(m) if progress_factory else None
        evidence = [] if m.aligner is not None else None
        H, failed, seconds = run_method(m, pairs, iters=iters, batch_size=batch_size, progress=cb, evidence=evidence)
        ace = corner_errors(H, pairs.H_gt, wh) if pairs.points is None else point_errors(H, pairs.H_gt, pairs.points)
        rec = {"method": m.spec, "label": m.label, "kind": m.kind,
               "pipeline": None if m.pipeline is None else m.pipeline.describe()}
        rec.update(summarize(ace, int(failed.sum()), seconds))
        if m.aligner is not None:
            rec["batch_size"] = int(batch_size)
            rec["iters"] = int(iters if iters is not None else m.aligner.iters)
        rec["ace"] = [round(float(v), 5) for v in ace]
        if m.aligner is not None:
            scores = [None if f else _score(pairs.src[i], pairs.tgt[i], H[i], evidence[i]) for i, f in enumerate(failed)]
            rec["score"] = [None if s is None else round(s, 5) for s in scores]
            rec["status"] = [conf.status(s) for s in scores]
        out.append(rec)
    return out


def _score(src, tgt, H, refine: dict | None) -> float:
    """The confidence score of the answer ``H`` (``tgt_H_src``) as ``ihn align`` computes it."""
    src, tgt = (cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img for img in (src, tgt))
    return conf.assess(src, tgt, H, "fast", refine=refine).score
