"""Timing of an aligner: latency, the network's stage split, peak memory, and ``ihn bench``'s run.

Wall time with ``time.perf_counter``, after warm-up calls, with ``torch.cuda.synchronize()``
around every measured region on CUDA. The network's time is split into encoder / correlation
volume / iterations with forward hooks on ``model.encoder`` and the estimators
(``model.est1``, ``model.est2``) during a separate pass; an estimator builds its correlation
volume inside its forward, so the volume is timed by building it again (``Estimator.volume``)
from the features the estimator received (the model files are not changed), and the
iterations are the estimator's time minus that. Peak memory is the process's peak RSS
(``getrusage``) on CPU and ``torch.cuda.max_memory_allocated`` on CUDA.
"""

from __future__ import annotations

import math
import resource
import sys
import time

import numpy as np

from ..errors import EstimateError
from ..pipeline import NETWORK
from .baselines import BASELINE_LABELS, sift_magsac, sift_ransac
from .pairs import PairSet


# The network alone is what is timed, whatever the aligner's own pipeline.
_NET = NETWORK.as_dict()

__all__ = ["latency_stats", "stage_split", "peak_memory", "reset_peak_memory", "run_bench", "run_fullres_bench",
           "run_pipeline_bench"]


def _sync(device) -> None:
    """Wait for a CUDA device's queued work; nothing on the CPU or for the onnx engine (``device`` None)."""
    if device is not None and getattr(device, "type", str(device)).startswith("cuda"):
        import torch

        torch.cuda.synchronize(device)


def latency_stats(ms) -> dict:
    """``{"mean", "median", "p90", "min"}`` of a list of latencies (ms)."""
    a = np.asarray(ms, np.float64)
    return {"mean": float(a.mean()), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "min": float(a.min())}


def _time_each(fn, items, device=None) -> np.ndarray:
    """Call ``fn(*item)`` for each item; wall time of each call in ms (synchronised on CUDA)."""
    out = []
    for item in items:
        _sync(device)
        t0 = time.perf_counter()
        fn(*item)
        _sync(device)
        out.append((time.perf_counter() - t0) * 1000.0)
    return np.asarray(out)


class _StageClock:
    """Forward hooks that add up the time spent in ``model.encoder`` and the estimators, and keep
    the features each estimator received (to time its correlation volume afterwards)."""

    def __init__(self, model, device):
        self.device = device
        self.totals = {"encoder": 0.0, "estimator": 0.0}
        self.features = []  # (estimator, feat_s, feat_t) per estimator call
        self._start = {}
        self._handles = []
        parts = [("encoder", model.encoder), ("estimator", model.est1), ("estimator", getattr(model, "est2", None))]
        for stage, module in parts:
            if module is None:
                continue
            self._handles.append(module.register_forward_pre_hook(self._pre(stage, module)))
            self._handles.append(module.register_forward_hook(self._post(stage)))

    def _pre(self, stage, module):
        def hook(mod, args):
            if stage == "estimator":
                self.features.append((module, args[0], args[1]))
            _sync(self.device)
            self._start[stage] = time.perf_counter()

        return hook

    def _post(self, stage):
        def hook(mod, args, output):
            _sync(self.device)
            self.totals[stage] += time.perf_counter() - self._start.pop(stage)

        return hook

    def remove(self):
        for h in self._handles:
            h.remove()


def stage_split(aligner, pairs: PairSet, *, iters: int | None = None) -> dict:
    """Median time per pair (ms) of each part of the network, one pair at a time.

    A separate pass with forward hooks on ``model.encoder`` / ``model.est1`` (/ ``est2``); the
    correlation volume is timed by building it again (``Estimator.volume``) from the features each
    estimator received, under the same autocast, and the iterations are the estimator's time
    minus it. ``other`` is the rest of ``Aligner.align``: resizing, DLT and the frame change.

    Returns:
        ``{"encoder", "corr", "iters", "other", "total"}`` (medians over the pairs, ms; the parts'
        medians need not add up to the total's exactly).
    """
    import torch

    dev = aligner.engine.torch_device
    autocast = dict(device_type=dev.type, dtype=torch.bfloat16, enabled=aligner.precision == "bf16")
    rows = {k: [] for k in ("encoder", "corr", "iters", "other", "total")}
    clock = _StageClock(aligner.model, dev)
    try:
        for s, t in zip(pairs.src, pairs.tgt):
            clock.totals = {"encoder": 0.0, "estimator": 0.0}
            clock.features = []
            _sync(dev)
            t0 = time.perf_counter()
            try:
                aligner.align(s, t, iters=iters, **_NET)
            except EstimateError:
                pass  # a random-init network may answer nonsense; its time still counts
            _sync(dev)
            total = time.perf_counter() - t0
            corr = 0.0
            with torch.inference_mode(), torch.autocast(**autocast):
                for est, fs, ft in clock.features:
                    _sync(dev)
                    c0 = time.perf_counter()
                    est.volume(fs, ft)
                    _sync(dev)
                    corr += time.perf_counter() - c0
            enc, est = clock.totals["encoder"], clock.totals["estimator"]
            rows["encoder"].append(enc)
            rows["corr"].append(min(corr, est))
            rows["iters"].append(max(est - corr, 0.0))
            rows["other"].append(max(total - enc - est, 0.0))
            rows["total"].append(total)
    finally:
        clock.remove()
    return {k: float(np.median(v)) * 1000.0 for k, v in rows.items()}


def reset_peak_memory(device) -> None:
    """Start a new CUDA peak-memory count (nothing to do on CPU: RSS peaks cannot be reset).

    ``device``: a torch device, or None (the onnx engine: the CPU)."""
    if device is not None and device.type == "cuda":
        import torch

        torch.cuda.reset_peak_memory_stats(device)


def peak_memory(device) -> dict:
    """``{"what", "mib"}``: CUDA's ``max_memory_allocated`` since the last reset on CUDA, else the
    process's peak resident set size (whole process lifetime, everything in it)."""
    if device is not None and device.type == "cuda":
        import torch

        return {"what": "CUDA max memory allocated", "mib": torch.cuda.max_memory_allocated(device) / 2**20}
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_bytes = rss if sys.platform == "darwin" else rss * 1024  # Linux reports KiB, macOS bytes
    return {"what": "process peak RSS", "mib": rss_bytes / 2**20}


def run_bench(aligner, pairs: PairSet, *, warmup: int = 5, iters: int | None = None, batch_size: int = 1,
              baseline: bool = True, split: bool = True) -> dict:
    """Time ``aligner`` on ``pairs`` (and SIFT+RANSAC on the same pairs).

    Order: ``warmup`` untimed pairs; each pair in sequence through ``Aligner.align`` (batch 1, the
    network alone, :data:`ihn_cli.pipeline.NETWORK`: resize, network, frame change); the stage split
    (:func:`stage_split`); with ``batch_size`` > 1, ``Aligner.align_batch`` over the pairs (cycled
    to whole batches) after one untimed batch; SIFT+RANSAC after its own warm-up.

    Returns:
        a JSON-able dict: ``latency_ms`` (mean, median, p90, min), ``fps`` (1000 / mean latency),
        ``split_ms``, ``batched`` (``{"batch_size", "pairs_per_s"}`` or None), ``peak_memory``,
        ``baseline`` (SIFT's ``latency_ms``, ``fps``, ``failures``) or None, ``ratio``
        (IHN fps / SIFT fps) or None.
    """
    dev = getattr(aligner.engine, "torch_device", None)  # None: the onnx engine, on the CPU
    items = list(zip(pairs.src, pairs.tgt))
    warm = [items[i % len(items)] for i in range(warmup)]
    reset_peak_memory(dev)

    def align(s, t):
        try:
            aligner.align(s, t, iters=iters, **_NET)
        except EstimateError:
            pass  # untrained networks may give degenerate answers; speed is what is measured

    _time_each(align, warm, dev)
    lat = _time_each(align, items, dev)
    out = {"latency_ms": latency_stats(lat), "fps": 1000.0 / float(lat.mean())}
    # The split hooks the torch modules; the onnx engine's graph is one call (profile it with onnxruntime).
    out["split_ms"] = stage_split(aligner, pairs, iters=iters) if split and aligner.model is not None else None

    out["batched"] = None
    if batch_size > 1:
        n = math.ceil(len(items) / batch_size) * batch_size
        cycled = [items[i % len(items)] for i in range(n)]
        aligner.align_batch(cycled[:batch_size], iters=iters, batch_size=batch_size, on_error="return", **_NET)
        _sync(dev)
        t0 = time.perf_counter()
        aligner.align_batch(cycled, iters=iters, batch_size=batch_size, on_error="return", **_NET)
        _sync(dev)
        out["batched"] = {"batch_size": int(batch_size), "pairs": n, "pairs_per_s": n / (time.perf_counter() - t0)}
    out["peak_memory"] = peak_memory(dev)

    out["baseline"] = out["ratio"] = None
    if baseline:
        for s, t in warm:
            sift_ransac(s, t)
        results = []

        def sift(s, t):
            results.append(sift_ransac(s, t))

        sl = _time_each(sift, items)
        out["baseline"] = {"method": "sift", "label": BASELINE_LABELS["sift"], "latency_ms": latency_stats(sl),
                           "fps": 1000.0 / float(sl.mean()), "failures": sum(r is None for r in results)}
        out["ratio"] = out["fps"] / out["baseline"]["fps"]
    return out


def run_fullres_bench(aligner, pairs: PairSet, *, warmup: int = 2, iters: int | None = None,
                      baseline: bool = True) -> dict:
    """Time the full-resolution refinement (:func:`ihn_cli.fullres.refine_or_restart`) on ``pairs``,
    and SIFT+RANSAC on the same pairs, interleaved pair by pair (so that a busy machine slows both alike).

    The refinement starts from the network's answer (``aligner.align``, one pass, untimed) and is
    timed on its own, gray conversion included, as ``Aligner.align(refine="fullres")`` runs it: its
    retries where the first answer is doubtful, their network passes included.

    Returns:
        a JSON-able dict: ``size`` ``[w, h]`` of the first pair, ``megapixels`` (its area / 1e6),
        ``latency_ms``, ``s_per_megapixel`` (median), ``refined`` (pairs whose refinement was kept),
        ``baseline`` (SIFT's ``latency_ms``, ``failures``) or None, ``ratio`` (SIFT's median time /
        the refinement's) or None.
    """
    import cv2

    from .. import geometry as geo
    from ..fullres import refine_or_restart
    from ..refine import prewarp

    def gray(img):
        return cv2.cvtColor(np.ascontiguousarray(img, np.float32) / 255.0, cv2.COLOR_RGB2GRAY)

    def refine(s, t, H):
        def network(starts):  # one network pass from each estimate, as the aligner gives the refinement
            out = []
            for H_ in starts:
                try:
                    H_net = aligner.align(prewarp(s, H_, (t.shape[1], t.shape[0])), t, iters=iters, **_NET).tgt_H_src
                except EstimateError:
                    out.append(None)
                    continue
                out.append(geo.compose(H_net, H_))
            return out

        return refine_or_restart(gray(s), gray(t), H, network=network)

    starts = []
    for s, t in zip(pairs.src, pairs.tgt):
        try:
            starts.append(aligner.align(s, t, iters=iters, **_NET).tgt_H_src)
        except EstimateError:
            starts.append(np.eye(3))  # an untrained network: the refinement is still timed
    items = list(zip(pairs.src, pairs.tgt, starts))
    for k in range(warmup):
        s, t, H = items[k % len(items)]
        refine(s, t, H)
        if baseline:
            sift_ransac(s, t)
    lat, sl, kept, failures = [], [], 0, 0
    for s, t, H in items:
        t0 = time.perf_counter()
        kept += refine(s, t, H).refined
        lat.append((time.perf_counter() - t0) * 1000.0)
        if baseline:
            t0 = time.perf_counter()
            failures += sift_ransac(s, t) is None
            sl.append((time.perf_counter() - t0) * 1000.0)
    h, w = pairs.src[0].shape[:2]
    mpx = w * h / 1e6
    out = {"size": [int(w), int(h)], "megapixels": mpx, "latency_ms": latency_stats(lat),
           "s_per_megapixel": float(np.median(lat)) / 1000.0 / mpx, "refined": int(kept),
           "baseline": None, "ratio": None}
    if baseline:
        out["baseline"] = {"method": "sift", "label": BASELINE_LABELS["sift"], "latency_ms": latency_stats(sl),
                           "failures": int(failures)}
        out["ratio"] = float(np.median(sl)) / float(np.median(lat))
    return out


def run_pipeline_bench(aligner, pairs: PairSet, *, warmup: int = 1, iters: int | None = None,
                       baseline: bool = True) -> dict:
    """Time the whole default pipeline (:data:`ihn_cli.pipeline.DEFAULT`, what ``ihn align`` runs:
    network passes, the refinement and its other candidates, the confidence) on ``pairs``, and SIFT+MAGSAC++
    on the same pairs, interleaved pair by pair (so that a busy machine slows both alike).

    Each call is timed from the two arrays to the answer (``Aligner.align``; the baseline's gray
    conversion included), after ``warmup`` untimed pairs of each. A pair the pipeline cannot answer
    still counts its time.

    Returns:
        a JSON-able dict: ``size`` ``[w, h]`` of the first pair, ``pairs``, ``seconds`` (the
        pipeline's ``{"mean", "median", "p90", "min"}``), ``seconds_each`` (per pair), ``errors_px``
        (its error on each pair: :func:`ihn_cli.evaluate.metrics.corner_errors`, or the point error
        where ``pairs`` has points; a failure scored as the identity), ``failures``, ``baseline``
        (SIFT+MAGSAC++'s ``seconds``, ``seconds_each``, ``errors_px``, ``failures``) or None,
        ``ratio`` (``{"median", "p90"}``: the pipeline's / the baseline's) or None.
    """
    from ..pipeline import DEFAULT
    from .metrics import corner_errors, point_errors

    default = DEFAULT.as_dict()
    items = list(zip(pairs.src, pairs.tgt))

    def pipeline(s, t):
        try:
            return aligner.align(s, t, iters=iters, **default).tgt_H_src
        except EstimateError:
            return None

    for k in range(warmup):
        s, t = items[k % len(items)]
        pipeline(s, t)
        if baseline:
            sift_magsac(s, t)
    runs = {"pipeline": ([], []), "baseline": ([], [])}
    for s, t in items:
        for name, fn in (("pipeline", pipeline), ("baseline", sift_magsac)):
            if name == "baseline" and not baseline:
                continue
            t0 = time.perf_counter()
            H = fn(s, t)
            runs[name][0].append(time.perf_counter() - t0)
            runs[name][1].append(H)

    def errors(Hs):
        est = np.stack([np.eye(3) if H is None else H for H in Hs])
        e = corner_errors(est, pairs.H_gt, pairs.src_wh) if pairs.points is None else \
            point_errors(est, pairs.H_gt, pairs.points)
        return [round(float(v), 4) for v in e]

    h, w = pairs.src[0].shape[:2]
    sec, Hs = runs["pipeline"]
    out = {"size": [int(w), int(h)], "pairs": len(items), "seconds": latency_stats(sec), "seconds_each": sec,
           "errors_px": errors(Hs), "failures": sum(H is None for H in Hs), "baseline": None, "ratio": None}
    if baseline:
        bsec, bHs = runs["baseline"]
        out["baseline"] = {"method": "magsac", "label": BASELINE_LABELS["magsac"], "seconds": latency_stats(bsec),
                           "seconds_each": bsec, "errors_px": errors(bHs), "failures": sum(H is None for H in bHs)}
        b = out["baseline"]["seconds"]
        out["ratio"] = {k: out["seconds"][k] / b[k] for k in ("median", "p90")}
    return out
